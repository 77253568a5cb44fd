from services.rsu_server.service import main

raise SystemExit(main())
