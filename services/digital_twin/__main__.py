from services.digital_twin.service import main

raise SystemExit(main())
