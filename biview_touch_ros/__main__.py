"""``python -m biview_touch_ros``: the ``biview-touch`` command."""

import sys

from biview_touch_ros.cli import main

sys.exit(main())
