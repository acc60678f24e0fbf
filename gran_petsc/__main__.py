from gran_petsc.cli import main

raise SystemExit(main())
