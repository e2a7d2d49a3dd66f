from kalmanbc.cli import main

raise SystemExit(main())
