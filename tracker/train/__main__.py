from tracker.train.cli import main

raise SystemExit(main())
