"""``python -m daq.cli``: daqctl, as the ``daqctl`` script starts it."""

import sys

from .main import main

sys.exit(main())
