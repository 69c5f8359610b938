"""The acquisition daemon ``daqd``, its sessions (MCAP) and the ``daqctl`` command line."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("shoulder-daq")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
