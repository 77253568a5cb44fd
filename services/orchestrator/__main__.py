from services.orchestrator.service import main

raise SystemExit(main())
