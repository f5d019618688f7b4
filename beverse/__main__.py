from beverse.cli import main

raise SystemExit(main())
