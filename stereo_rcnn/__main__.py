from stereo_rcnn.cli import main

raise SystemExit(main())
