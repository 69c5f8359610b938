"""The reopen schedule the serial and can drivers share (drivers.reconnect)."""

import time

import pytest

from drivers.base import DriverConfigError, DriverIOError
from drivers.reconnect import Backoff, check_rate_and_backoff


def _refuse() -> None:
    raise DriverIOError("cannot open /dev/gone: no such file")


def test_failures_double_the_wait_up_to_the_maximum_and_a_loss_restarts_it():
    b = Backoff(0.1, 0.5)
    before = time.monotonic()
    b.lost()
    assert b.lost_at >= before and b.next_attempt == pytest.approx(b.lost_at + 0.1)
    waits = []
    for k in range(4):
        b.failed(100.0 + k)
        waits.append(b.next_attempt - (100.0 + k))
    assert waits == pytest.approx([0.2, 0.4, 0.5, 0.5])
    b.lost()
    assert b.next_attempt - b.lost_at == pytest.approx(0.1)
    lost_at = b.lost_at
    assert b.reopened(lost_at + 3.0) == pytest.approx(3.0)
    assert b.lost_at is None


def test_a_device_missing_at_start_is_an_error_unless_waiting_and_then_retried_at_once():
    with pytest.raises(DriverIOError, match="/dev/gone"):
        Backoff(0.1, 2.0).open_or_wait(_refuse, wait=False)
    b = Backoff(0.1, 2.0)
    device, why = b.open_or_wait(_refuse, wait=True)
    assert device is None and why == "cannot open /dev/gone: no such file"
    assert b.lost_at is not None and b.next_attempt <= b.lost_at
    assert b.open_or_wait(lambda: "port", wait=True) == ("port", "")


@pytest.mark.parametrize("config, message", [
    ({"rate_hz": 0}, r"^driver\.rate_hz: 0 must be a positive number$"),
    ({"reconnect_max_s": float("inf")}, r"^driver\.reconnect_max_s: inf must be a positive"),
    ({"reconnect_min_s": -1.0}, r"^driver\.reconnect_min_s: -1\.0 must be a positive"),
    ({"reconnect_min_s": 1, "reconnect_max_s": 0.5},
     r"^driver\.reconnect_min_s: 1 exceeds driver\.reconnect_max_s = 0\.5$"),
])
def test_bad_rate_or_backoff_names_the_key(config, message):
    with pytest.raises(DriverConfigError, match=message):
        check_rate_and_backoff(config)


def test_good_rate_and_backoff_pass():
    check_rate_and_backoff({})
    check_rate_and_backoff({"rate_hz": 20, "reconnect_min_s": 2.0, "reconnect_max_s": 2})


# -- the loop, through the real backends (drivers.reconnect.ReconnectingDriver) -------------

import itertools
import re
import socket
import threading
import types
from pathlib import Path

import can

from drivers.base import Frame, open_driver
from drivers.emulator import EmulatorProcess
from drivers.framing import encode_binary, encode_can

ROOT = Path(__file__).resolve().parents[1]
_channels = itertools.count()


def close_during_read(drv) -> float:
    """Close ``drv`` while another thread waits in ``read(None)``; the seconds from
    close() to that read returning None (the backoff in these tests is 30 s or more)."""
    result: list = []
    returned = threading.Event()

    def reader() -> None:
        result.append(drv.read(None))
        returned.set()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    assert not returned.wait(0.3), "read returned without a frame or a close"
    t0 = time.monotonic()
    drv.close()
    assert returned.wait(10.0), "close() did not end the read"
    t.join(1.0)
    assert result == [None]
    return time.monotonic() - t0


def lose_virtual_bus(drv) -> None:
    """What an unplugged adapter does to python-can: every call on the bus raises."""
    drv._device.shutdown()


def test_close_ends_the_reconnect_wait_at_once_serial(tmp_path):
    drv = open_driver({"name": "serial", "port": str(tmp_path / "ttyGONE"),
                       "wait_for_port": True, "reconnect_min_s": 30.0, "reconnect_max_s": 60.0})
    assert drv.read(0) is None and not drv.connected     # first reopen failed: next in 60 s
    assert close_during_read(drv) < 1.0
    assert drv.stats.reconnects == 0


def test_close_ends_the_reconnect_wait_at_once_can():
    channel = f"test-reconnect-{next(_channels)}"
    drv = open_driver({"name": "can", "interface": "virtual", "channel": channel,
                       "reconnect_min_s": 30.0, "reconnect_max_s": 60.0})
    lose_virtual_bus(drv)
    assert drv.read(0.1) is None and not drv.connected   # lost; the reopen is 30 s away
    assert drv.stats.bus_errors == 1
    assert close_during_read(drv) < 1.0
    assert drv.stats.reconnects == 0
    assert any("lost" in e.message for e in drv.pop_events())


def test_can_bus_lost_and_reopened_delivers_what_follows_with_the_gap():
    channel = f"test-reconnect-{next(_channels)}"
    frames = [Frame((k, 2 * k, 3 * k, 4 * k), k, 0) for k in range(40)]
    with can.Bus(interface="virtual", channel=channel) as tx, \
            open_driver({"name": "can", "interface": "virtual", "channel": channel,
                         "rate_hz": 20.0, "reconnect_min_s": 0.05,
                         "reconnect_max_s": 0.1}) as drv:
        for f in frames[:10]:
            tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=encode_can(f)))
        first = [drv.read(1.0) for _ in range(10)]
        lose_virtual_bus(drv)
        assert drv.read(0.02) is None and not drv.connected
        end = time.monotonic() + 5.0
        while not drv.connected and time.monotonic() < end:
            drv.read(0.05)
        assert drv.connected, "the virtual bus was not reopened"
        for f in frames[25:]:                  # 10..24 went out while it was away
            tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=encode_can(f)))
        after = [drv.read(1.0) for _ in range(15)]
        events = [e.message for e in drv.pop_events()]
        assert drv.stats.reconnects == 1 and drv.stats.bus_errors == 1
        assert drv.clock.anchors == 2         # the clock model started afresh at the reopen
    assert [s.seq for s in first] == list(range(10))
    assert [s.seq for s in after] == list(range(25, 40))
    assert after[0].gap == 15 and all(s.gap == 0 for s in after[1:])
    assert any(re.match(rf"can: virtual:{channel} lost \(", m) for m in events)
    assert any(re.match(rf"can: virtual:{channel} reopened after \d", m) for m in events)


def test_serial_unplug_and_replug_then_close_while_unplugged(tmp_path):
    link = tmp_path / "usb-LVDT_ADC-if00"
    with EmulatorProcess(link, ["--framing", "binary", "--rate", "100", "--seed", "5",
                                "--unplug-after", "0.5", "--replug-after", "0.5",
                                "--unplug-count", "2"]):
        drv = open_driver({"name": "serial", "port": str(link), "rate_hz": 100.0,
                           "reconnect_min_s": 0.05, "reconnect_max_s": 0.1})
        got = []
        end = time.monotonic() + 10.0
        while drv.stats.reconnects < 1 and time.monotonic() < end:
            if (s := drv.read(0.2)) is not None:
                got.append(s)
        assert drv.stats.reconnects == 1
        got += [s for s in (drv.read(1.0) for _ in range(20)) if s is not None]
        assert len(got) > 40 and sum(1 for s in got if s.gap) == 1   # the outage: one gap
        while drv.connected and time.monotonic() < end:    # the second unplug
            drv.read(0.05)
        assert not drv.connected
        drv._backoff.min_s = drv._backoff.max_s = 60.0     # the replug is never reached
        drv._backoff.lost()
        assert close_during_read(drv) < 1.0


# -- the documented example: a new reconnecting driver is one short file ------------------

def documented_driver() -> type:
    """The TCP driver of docs/drivers.md ("Writing a reconnecting driver"), as written."""
    text = (ROOT / "docs/drivers.md").read_text()
    section = text[text.index("## Writing a reconnecting driver"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    module = types.ModuleType("tcp_adc")
    exec(compile(code, "docs/drivers.md", "exec"), module.__dict__)
    return module.TcpDriver


def test_the_documented_tcp_driver_reads_reconnects_and_closes():
    TcpDriver = documented_driver()
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    frames = [Frame((k, 100 + k, 200 + k, 300 + k), k, 0) for k in range(30)]

    def board() -> None:
        for part in (frames[:10], frames[20:]):      # 10..19 sent while nobody listened
            conn, _ = server.accept()
            conn.sendall(b"".join(encode_binary(f) for f in part))
            time.sleep(0.2)
            conn.close()

    t = threading.Thread(target=board, daemon=True)
    t.start()
    drv = TcpDriver.from_config({"host": "127.0.0.1", "port": port,
                                 "reconnect_min_s": 0.05, "reconnect_max_s": 0.1})
    got = []
    end = time.monotonic() + 10.0
    while len(got) < 20 and time.monotonic() < end:
        if (s := drv.read(0.2)) is not None:
            got.append(s)
    t.join(5.0)
    server.close()
    assert [s.seq for s in got] == list(range(10)) + list(range(20, 30))
    assert got[10].gap == 10 and drv.stats.reconnects == 1
    events = [e.message for e in drv.pop_events()]
    assert any(m.startswith(f"tcp: 127.0.0.1:{port} lost (") for m in events)
    drv.read(0.3)                                  # the board is gone: now waiting to reconnect
    drv._backoff.min_s = drv._backoff.max_s = 60.0
    drv._backoff.lost()
    assert close_during_read(drv) < 1.0
