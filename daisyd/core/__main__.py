"""``python -m daisyd.core ADDRESS REALTIME_PRIORITY``: the control core's process (started by the daemon)."""

import sys

from daisyd.core.process import main

sys.exit(main())
