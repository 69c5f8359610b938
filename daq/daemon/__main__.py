"""``python -m daq.daemon``: daqd, as the ``daqd`` script starts it."""

import sys

from .daqd import main

sys.exit(main())
