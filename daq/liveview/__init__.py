"""The live view's room (``daqd-foxglove``): the bridge from daqd's live stream on the
control socket to a Foxglove WebSocket server. It imports the shared modules at the top
of ``daq/`` only (tests/test_rooms.py)."""
