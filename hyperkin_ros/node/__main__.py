"""``python -m hyperkin_ros.node``: the ``hyperkin_node`` console script."""

import sys

from .main import main

sys.exit(main())
