"""The acquisition daemon ``daqd``, its sessions (MCAP) and the ``daqctl`` command line."""

from calib import __version__

__all__ = ["__version__"]
