from caret.cli import main

raise SystemExit(main())
