"""The command line's room (``daqctl``): the parser (:mod:`daq.cli.main`), one module per
group of commands in ``commands/``, and what only the commands use (colours, the job
screen, the verdict, the report's plots, the demo). It imports the shared modules at the
top of ``daq/``, never ``daq.daemon`` nor ``daq.liveview`` (tests/test_rooms.py)."""
