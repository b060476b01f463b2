"""``python -m mocks.ur_controller``: the simulator in the foreground (``--help``)."""

from mocks.ur_controller.process import main

raise SystemExit(main())
