from usv_swarm.cli import main

raise SystemExit(main())
