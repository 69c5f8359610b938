"""``python -m daq.liveview``: the live-view bridge, as the ``daqd-foxglove`` script starts
it."""

import sys

from .bridge import main

sys.exit(main())
