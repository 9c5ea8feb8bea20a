from model.bench.run import main

raise SystemExit(main())
