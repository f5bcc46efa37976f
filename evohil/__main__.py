from evohil.cli import main

raise SystemExit(main())
