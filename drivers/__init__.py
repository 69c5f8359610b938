"""Drivers: bytes or CAN frames from the A/D board in, :class:`Sample` records out.

The contract and the plugin machinery are in :mod:`drivers.base` (re-exported here);
the board's sample instants from its counter in :mod:`drivers.clock`; the loop that
reopens a lost device in :mod:`drivers.reconnect`; the wire formats in
:mod:`drivers.framing`; the plugins we ship are :mod:`drivers.sim`,
:mod:`drivers.serial` and :mod:`drivers.can`, imported only when named; the board
emulator is :mod:`drivers.emulator`.
"""

from .base import (Driver, DriverConfigError, DriverError, DriverEvent, DriverIOError,
                   DriverNotAvailable, DriverStats, Frame, Sample, available_drivers,
                   check_keys, load_driver, open_driver)

__all__ = ["Driver", "Frame", "Sample", "DriverStats", "DriverEvent", "DriverError",
           "DriverNotAvailable", "DriverConfigError", "DriverIOError", "available_drivers",
           "load_driver", "open_driver", "check_keys"]
