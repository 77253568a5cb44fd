from services.pt_simulator.service import main

raise SystemExit(main())
