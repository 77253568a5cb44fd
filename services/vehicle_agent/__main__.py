from services.vehicle_agent.service import main

raise SystemExit(main())
