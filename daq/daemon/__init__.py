"""The daemon's room (``daqd``): the composition root (:mod:`daq.daemon.daqd`), the
acquisition loop and its listeners (recorder, live state, live stream, health, notify,
metrics), the calibration jobs and their worker process. It imports the shared modules at
the top of ``daq/``, never ``daq.cli`` nor ``daq.liveview`` (tests/test_rooms.py)."""
