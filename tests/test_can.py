"""The CAN driver: python-can's ``virtual`` bus in-process, ``slcan`` across processes
against the emulator on a pty, and SocketCAN when a vcan interface exists."""

from __future__ import annotations

import itertools
import socket
import time
from pathlib import Path

import can
import cantools
from can.interfaces.virtual import VirtualBus
import pytest

from conftest import assert_close_ends_blocked_read
from drivers.base import Frame, open_driver
from drivers.emulator import EmulatorProcess, read_sent_log
from drivers.framing import encode_can

_channels = itertools.count()
RATE = 200.0


@pytest.fixture
def channel() -> str:
    """A virtual channel no other test shares."""
    return f"test-can-{next(_channels)}"


def board_frames(n: int) -> list[Frame]:
    return [Frame(((13 * k) % 4096, (29 * k) % 4096, 4095 - k % 4096, 2048), k, k % 3)
            for k in range(n)]


def message(data: bytes, arbitration_id: int = 0x181, **kw) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data, **kw)


def drain(drv) -> list:
    out = []
    while (s := drv.read(0.2)) is not None:
        out.append(s)
    return out


# -- virtual bus, in-process ---------------------------------------------------------------

def test_virtual_bus_frames_and_seq_wrap(channel):
    fs = board_frames(600)
    with can.Bus(interface="virtual", channel=channel) as tx, \
            open_driver({"name": "can", "interface": "virtual", "channel": channel,
                         "rate_hz": 1000.0}) as drv:
        for f in fs:
            tx.send(message(encode_can(f)))
        got = drain(drv)
        assert drv.stats.frames == 600 and drv.stats.gaps == 0
    assert [(s.counts, s.seq, s.status) for s in got] == \
        [(f.counts, f.seq % 256, f.status) for f in fs]


def test_virtual_bus_ignores_other_traffic_counts_bad_frames_and_errors(channel):
    good = board_frames(4)
    with can.Bus(interface="virtual", channel=channel) as tx, \
            open_driver({"name": "can", "interface": "virtual", "channel": channel}) as drv:
        tx.send(message(encode_can(good[0])))
        tx.send(message(encode_can(good[1]), arbitration_id=0x182))          # another node
        tx.send(can.Message(arbitration_id=0x181, is_extended_id=True,
                            data=encode_can(good[1])))                      # 29-bit id
        tx.send(message(b"", is_remote_frame=True))
        tx.send(message(encode_can(good[1])[:7]))                           # wrong length
        tx.send(message(encode_can(good[1])[:7] + b"\x80"))                 # reserved status
        for _ in range(5):
            tx.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8))  # bus-off
        tx.send(can.Message(arbitration_id=0x04, is_error_frame=True, dlc=8))
        tx.send(message(encode_can(good[2])))
        got = drain(drv)
        events = [e.message for e in drv.pop_events()]
        stats = drv.stats
    assert [s.counts for s in got] == [good[0].counts, good[2].counts]
    assert got[1].gap == 1                    # seq 1 never arrived intact
    assert stats.invalid == 2 and stats.bus_errors == 6
    assert len(events) == 1 and "bus-off" in events[0]       # a burst is one event


class StatefulVirtual(VirtualBus):
    """A virtual bus whose controller state a test can set (as pcan/kvaser report it)."""

    instances: list["StatefulVirtual"] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._state = can.BusState.ACTIVE
        StatefulVirtual.instances.append(self)

    @property
    def state(self) -> can.BusState:
        return self._state


def test_controller_state_changes_are_reported(channel, monkeypatch):
    from drivers.can import CanDriver
    # register it as python-can registers its backends (a plugin would use entry points)
    monkeypatch.setitem(can.interfaces.BACKENDS, "stateful-virtual",
                        (__name__, "StatefulVirtual"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES",
                        can.util.VALID_INTERFACES | {"stateful-virtual"})
    with CanDriver("stateful-virtual", channel) as drv:
        bus = StatefulVirtual.instances[-1]
        bus._state = can.BusState.ERROR
        assert drv.read(1.5) is None
        assert drv.stats.bus_errors == 1
        bus._state = can.BusState.ACTIVE
        assert drv.read(1.5) is None
        events = [e.message for e in drv.pop_events()]
    assert events == ["can: controller ERROR (bus-off or error-passive)",
                      "can: controller back to ACTIVE"]


def test_close_from_another_thread_ends_a_blocked_read(channel):
    drv = open_driver({"name": "can", "interface": "virtual", "channel": channel})
    assert_close_ends_blocked_read(drv)
    assert drv.stats.reconnects == 0 and drv.stats.bus_errors == 0


def test_virtual_bus_with_a_user_dbc(channel, tmp_path):
    dbc = tmp_path / "board.dbc"
    dbc.write_text("""VERSION ""
NS_ :
BS_:
BU_: ADC DAQ
BO_ 2147484000 WIDE: 8 ADC
 SG_ a : 0|12@1+ (1,0) [0|4095] "" DAQ
 SG_ b : 16|12@1+ (1,0) [0|4095] "" DAQ
 SG_ c : 32|12@1+ (1,0) [0|4095] "" DAQ
 SG_ d : 48|12@1+ (1,0) [0|4095] "" DAQ
 SG_ seq : 12|4@1+ (1,0) [0|15] "" DAQ
 SG_ status : 28|4@1+ (1,0) [0|15] "" DAQ
""")
    db = cantools.database.load_file(str(dbc))
    msg = db.get_message_by_name("WIDE")
    assert msg.is_extended_frame
    fs = [Frame(f.counts, f.seq % 16, f.status) for f in board_frames(40)]
    with can.Bus(interface="virtual", channel=channel) as tx, \
            open_driver({"name": "can", "interface": "virtual", "channel": channel,
                         "dbc": str(dbc), "message": "WIDE", "extended_id": True,
                         "rate_hz": 1000.0,
                         "signals": {"c1": "a", "c2": "b", "c3": "c", "c4": "d"}}) as drv:
        assert drv.frame_id == msg.frame_id and drv.seq_modulus == 16
        for f in fs:
            data = msg.encode({"a": f.counts[0], "b": f.counts[1], "c": f.counts[2],
                               "d": f.counts[3], "seq": f.seq, "status": f.status})
            tx.send(can.Message(arbitration_id=msg.frame_id, is_extended_id=True, data=data))
        got = drain(drv)
    assert [(s.counts, s.seq, s.status) for s in got] == [(f.counts, f.seq, f.status) for f in fs]


def test_unknown_message_in_dbc_is_a_config_error(tmp_path):
    from drivers.base import DriverConfigError
    dbc = Path(__file__).resolve().parents[1] / "drivers" / "lvdt-adc.dbc"
    with pytest.raises(DriverConfigError, match=r"driver\.dbc: .*no message 'NOPE'.*LVDT_SAMPLE"):
        open_driver({"name": "can", "interface": "virtual", "channel": "x", "dbc": str(dbc),
                     "message": "NOPE"})


# -- slcan across processes ------------------------------------------------------------------

def check_can_log(samples: list, log: list[dict]) -> list[dict]:
    """Each delivered sample is the next intact one the board sent (8-bit seq on CAN).

    Returns the log entries from the first delivered sample to the last."""
    i = 0
    first = None
    for s in samples:
        start = i
        while not ("seq" in log[i] and log[i]["seq"] % 256 == s.seq
                   and tuple(log[i]["counts"]) == s.counts):
            i += 1
        assert log[i]["fate"] == "sent" and log[i]["status"] == s.status
        between = log[start:i]
        if start and not any(e.get("event") == "unplug" for e in between):
            assert all(e["fate"] != "sent" for e in between if "seq" in e)
        if start:
            assert s.gap == sum(1 for e in between if "seq" in e)
        first = i if first is None else first
        i += 1
    return log[first:i]


def slcan_config(link: Path) -> dict:
    return {"name": "can", "interface": "slcan", "channel": str(link), "rate_hz": RATE,
            "bus_options": {"sleep_after_open": 0.0}, "reconnect_min_s": 0.05,
            "reconnect_max_s": 0.2}


def test_slcan_against_emulator(tmp_path):
    link, log = tmp_path / "slcan0", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", "slcan", "--rate", str(RATE), "--seed", "2",
                                "--garbage-rate", "0.2", "--corrupt-rate", "0.1",
                                "--drop-rate", "0.05", "--sent-log", str(log)]):
        with open_driver(slcan_config(link)) as drv:
            got = [drv.read(2.0) for _ in range(300)]
            stats = drv.stats
    assert None not in got
    span = check_can_log(got, read_sent_log(log))
    corrupted = sum(1 for e in span if e.get("fate") == "corrupted")
    assert corrupted > 5
    # the 7-byte frames, plus the unreadable lines among the noise; neither a bus error
    assert stats.invalid > corrupted and stats.bus_errors == 0


def test_slcan_driver_sees_the_corrupt_rate_asked(tmp_path):
    """Every frame the emulator corrupts is one the driver counts invalid, and the
    emulator corrupts the share of frames asked: a binomial test over 1000 frames
    (p-value above 1e-5; a rate half the asked one gives about 1e-8)."""
    from scipy.stats import binomtest

    rate, link, log = 0.1, tmp_path / "slcan0", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", "slcan", "--rate", str(RATE), "--seed", "6",
                                "--corrupt-rate", str(rate), "--sent-log", str(log)]):
        with open_driver(slcan_config(link)) as drv:
            got = [drv.read(2.0) for _ in range(1000)]
            invalid = drv.stats.invalid
    assert None not in got
    entries = read_sent_log(log)
    last = check_can_log(got, entries)[-1]
    # what the driver has read: from the channel's opening to the last delivered sample
    opened = next(i for i, e in enumerate(entries) if e.get("fate") not in (None, "unsent"))
    end = next(i for i, e in enumerate(entries) if e is last)
    fates = [e["fate"] for e in entries[opened:end + 1] if "seq" in e]
    corrupted = fates.count("corrupted")
    assert invalid == corrupted                       # no noise: nothing else is invalid
    assert set(fates) <= {"sent", "corrupted"} and len(fates) >= 1000
    assert binomtest(corrupted, len(fates), rate).pvalue > 1e-5, (corrupted, len(fates))


def test_a_seed_faults_the_same_samples_whenever_the_port_opens(tmp_path):
    """Two boards of one seed, the second's port opened 0.5 s later (its first ~100
    samples unsent, and noise before others): every sample both sent has one fate."""
    fates = []
    for delay in (0.0, 0.5):
        link, log = tmp_path / f"slcan{delay}", tmp_path / f"sent{delay}.jsonl"
        with EmulatorProcess(link, ["--framing", "slcan", "--rate", str(RATE), "--seed", "9",
                                    "--garbage-rate", "0.5", "--corrupt-rate", "0.2",
                                    "--sent-log", str(log)]):
            time.sleep(delay)
            with open_driver(slcan_config(link)) as drv:
                assert None not in [drv.read(2.0) for _ in range(200)]
        fates.append({e["seq"]: e["fate"] for e in read_sent_log(log)
                      if e.get("fate") not in (None, "unsent")})
    both = sorted(fates[0].keys() & fates[1].keys())
    assert len(both) > 50 and "corrupted" in {fates[1][s] for s in both}
    assert [fates[0][s] for s in both] == [fates[1][s] for s in both]


def test_slcan_survives_adapter_unplug(tmp_path):
    link, log = tmp_path / "slcan0", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", "slcan", "--rate", str(RATE), "--seed", "3",
                                "--unplug-after", "1.0", "--replug-after", "0.5",
                                "--sent-log", str(log)]):
        with open_driver(slcan_config(link)) as drv:
            got = []
            end = time.monotonic() + 20
            while len(got) < 2.5 * RATE and time.monotonic() < end:
                if (s := drv.read(0.5)) is not None:
                    got.append(s)
            assert drv.stats.reconnects == 1 and drv.stats.bus_errors >= 1
            assert any("reopened" in e.message for e in drv.pop_events())
    check_can_log(got, read_sent_log(log))
    assert sum(1 for s in got if s.gap > 50) == 1


def test_slcan_adapter_plugged_in_after_start(tmp_path):
    link = tmp_path / "slcan0"
    with open_driver(dict(slcan_config(link), wait_for_bus=True)) as drv:
        assert drv.read(0.1) is None and "reconnecting" in drv.describe()
        with EmulatorProcess(link, ["--framing", "slcan", "--rate", str(RATE)]):
            got = [drv.read(5.0) for _ in range(20)]
        assert drv.stats.reconnects == 1
    assert None not in got
    assert [s.seq for s in got] == [(got[0].seq + k) % 256 for k in range(20)]


# -- SocketCAN -------------------------------------------------------------------------------

def _vcan() -> str | None:
    for name in ("vcan0", "vcan1"):
        if Path(f"/sys/class/net/{name}").exists():
            return name
    return None


@pytest.mark.skipif(not hasattr(socket, "AF_CAN") or _vcan() is None,
                    reason="no vcan interface: the vcan kernel module is not available on "
                           "this machine (modprobe vcan; ip link add vcan0 type vcan); the "
                           "same paths are covered by the virtual and slcan tests")
def test_socketcan_vcan():
    ch = _vcan()
    fs = board_frames(50)
    with can.Bus(interface="socketcan", channel=ch) as tx, \
            open_driver({"name": "can", "interface": "socketcan", "channel": ch,
                         "rate_hz": 1000.0}) as drv:
        for f in fs:
            tx.send(message(encode_can(f)))
        got = drain(drv)
    assert [s.counts for s in got] == [f.counts for f in fs]
