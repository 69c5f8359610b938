"""The clock model (drivers.clock): sample instants from seq and arrival times.

Synthetic boards: sample k taken at s_k = s0 + k P (1 + drift), read at a_k = s_k +
d_min + d_k with d_k >= 0 drawn from a heavy-tailed load (exponential plus rare
outliers of 20..150 ms). The estimate must follow s_k + d_min (the smallest delay
is a constant nobody can see), its intervals must be steady, and it must never go
backwards nor come after the arrival.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers.clock import ClockModel, envelope_line, estimate_times, lower_hull

RATE = 20.0
P_NS = 1e9 / RATE
D_MIN_NS = 1.3e6                     # 15 bytes at 115200 baud
T0_NS = 5_000_000_000_000


def loaded_delays(rng: np.random.Generator, n: int, mean_ms: float = 2.0,
                  outliers: float = 0.01) -> np.ndarray:
    """Positive delays, ns: exponential, plus a fraction of 20..150 ms outliers."""
    d = rng.exponential(mean_ms * 1e6, n)
    hit = rng.random(n) < outliers
    d[hit] += rng.uniform(20e6, 150e6, hit.sum())
    return d


def board(n: int, drift: float, rng: np.random.Generator, **load) -> tuple[np.ndarray, ...]:
    """(index, true instants + d_min, arrivals), ns."""
    k = np.arange(n)
    truth = T0_NS + k * P_NS * (1.0 + drift) + D_MIN_NS
    arrival = np.round(truth + loaded_delays(rng, n, **load)).astype(np.int64)
    return k, truth, arrival


def check_physical(est: np.ndarray, arrival: np.ndarray) -> None:
    assert np.all(np.diff(est) >= 0), "an estimate went backwards"
    assert np.all(est <= arrival), "an estimate later than its arrival"


def jitter_p99_ms(est: np.ndarray, skip: int = 0) -> float:
    """p99 of |interval - median interval|, ms (what the bench reports)."""
    iv = np.diff(est[skip:]).astype(float)
    return float(np.percentile(np.abs(iv - np.median(iv)), 99) / 1e6)


@pytest.mark.parametrize("drift", [-100e-6, 0.0, 100e-6])
def test_heavy_jitter_with_outliers_and_drift_give_steady_instants(drift):
    rng = np.random.default_rng(1)
    n = int(300 * RATE)                                        # 5 minutes
    k, truth, arrival = board(n, drift, rng)
    raw = np.diff(arrival).astype(float)
    assert np.percentile(np.abs(raw - P_NS), 99) > 5e6          # the input: > 5 ms jitter
    est = estimate_times(k, arrival, RATE)
    check_physical(est, arrival)
    settled = int(20 * RATE)                                   # after the first 20 s
    assert jitter_p99_ms(est, settled) < 0.02
    err = (est - truth)[settled:]
    assert np.max(np.abs(err)) < 0.3e6                          # within 0.3 ms of s_k + d_min
    # the drift is followed: 100 ppm is 5 us a sample, 30 ms over the run
    slope = np.polyfit(k[settled:], est[settled:].astype(float) - T0_NS, 1)[0]
    assert slope == pytest.approx(P_NS * (1 + drift), rel=2e-6)


def test_missing_samples_and_a_silence_do_not_disturb_it():
    rng = np.random.default_rng(2)
    k, truth, arrival = board(int(200 * RATE), 50e-6, rng)
    keep = rng.random(len(k)) > 0.1                             # 10 % lost frames
    keep[1500:1700] = False                                     # and 10 s of silence
    model = ClockModel(RATE)
    est = model.run(k[keep], arrival[keep])
    check_physical(est, arrival[keep])
    after = np.flatnonzero(keep) > 1700
    assert np.max(np.abs(est - truth[keep])[after]) < 0.3e6
    assert model.anchors == 1


def test_a_replug_reanchors_on_the_new_delays():
    """After reset() (the driver calls it on a reconnect) the old line is forgotten: the
    new adapter is 3 ms slower, and the board's clock is followed from the new anchor."""
    rng = np.random.default_rng(3)
    k, truth, arrival = board(int(120 * RATE), -80e-6, rng)
    cut = int(60 * RATE)
    arrival[cut:] += 3_000_000
    model = ClockModel(RATE)
    first = model.run(k[:cut], arrival[:cut])
    model.reset()
    second = model.run(k[cut + 40:], arrival[cut + 40:])       # 2 s away while replugged
    est = np.concatenate([first, second])
    check_physical(est, np.concatenate([arrival[:cut], arrival[cut + 40:]]))
    assert model.anchors == 2
    settled = int(20 * RATE)
    assert np.max(np.abs(second - (truth[cut + 40:] + 3e6))[settled:]) < 0.3e6
    assert jitter_p99_ms(second, settled) < 0.02


def test_a_board_that_restarts_is_reanchored_by_itself():
    """A board restarts 0.4 s after its last sample and counts from 0 again; with CAN's
    8-bit counter the driver may read that as 50 samples more (no jump to see): a frame
    then arrives 2 s earlier than the line allows, which no delay explains."""
    rng = np.random.default_rng(4)
    k1, truth1, arr1 = board(int(60 * RATE), 30e-6, rng)
    t_restart = truth1[-1] + 0.4e9
    k2 = np.arange(int(60 * RATE))
    truth2 = t_restart + k2 * P_NS * (1 - 40e-6)                # its crystal, a new phase
    arr2 = np.round(truth2 + loaded_delays(rng, len(k2))).astype(np.int64)
    model = ClockModel(RATE)
    idx = np.concatenate([k1, k1[-1] + 51 + k2])               # the count the driver made
    arrival = np.concatenate([arr1, arr2])
    est = model.run(idx, arrival)
    check_physical(est, arrival)
    assert model.anchors == 2
    second = est[len(k1):]
    settled = int(20 * RATE)
    assert np.max(np.abs(second - truth2)[settled:]) < 0.3e6
    assert jitter_p99_ms(second, settled) < 0.02


def test_a_backlog_read_at_once_after_the_open_converges():
    """Frames buffered before the port was opened come in one burst: their arrivals
    say little, the live ones after them settle the line."""
    rng = np.random.default_rng(5)
    k, truth, arrival = board(int(90 * RATE), 0.0, rng, mean_ms=0.5, outliers=0.0)
    arrival[:40] = arrival[40] - np.arange(40, 0, -1) * 1000    # 2 s of backlog, 1 us apart
    est = estimate_times(k, arrival, RATE)
    check_physical(est, arrival)
    settled = int(30 * RATE)
    assert np.max(np.abs(est - truth)[settled:]) < 0.3e6


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(st.integers(1, 300), st.integers(0, 10**10)),
                      min_size=1, max_size=300),
       rate=st.sampled_from([5.0, 20.0, 1000.0]))
def test_monotonic_and_never_after_arrival_for_any_input(steps, rate):
    index = np.cumsum([s[0] for s in steps])
    arrival = 10**12 + np.cumsum([s[1] for s in steps])
    est = estimate_times(index, arrival, rate)
    check_physical(est, arrival)


def test_lower_hull_and_envelope_line():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    y = np.array([2.0, 1.0, 1.5, 1.2, 3.0, 2.5])
    assert lower_hull(x, y).tolist() == [0, 1, 3, 5]
    alpha, beta = envelope_line(x, y, slope=0.05, max_skew=10.0)
    assert np.all(y >= alpha + beta * x - 1e-12)               # below every point
    assert beta == pytest.approx(0.1) and alpha == pytest.approx(0.9)   # the edge 1..3
    # a hull slope beyond the believable skew is clamped, through the lowest point
    alpha, beta = envelope_line(x, y, slope=1.0, max_skew=0.01)
    assert beta == pytest.approx(0.99) and np.min(y - beta * x) == pytest.approx(alpha)


def envelope_ms(index: np.ndarray, arrival: np.ndarray, est: np.ndarray, rate: float,
                first_s: float = 10.0) -> np.ndarray:
    """The lower envelope of arrival minus log time: its minimum per second of samples
    after the first ``first_s`` s, ms."""
    lag = (arrival - est).astype(float) / 1e6
    second = (index // int(round(rate))).astype(int)
    keep = second >= first_s
    return np.array([lag[keep & (second == s_)].min() for s_ in np.unique(second[keep])])


@pytest.mark.parametrize("rate_hz", [19.4, 19.6, 19.98, 20.4, 20.6])
def test_a_board_slower_or_faster_than_nominal_is_followed_and_reported(rate_hz):
    """The issue: 1000 ppm slow, the lag grew 0.75 -> 37 ms in 60 s; 2 % slow, 9 -> 1784
    ms in 90 s. Boards 3 % either way (19.4 .. 20.6 Hz on a nominal 20) under load."""
    rng = np.random.default_rng(7)
    n = int(90 * rate_hz)
    k = np.arange(n)
    truth = T0_NS + k * 1e9 / rate_hz + D_MIN_NS
    arrival = np.round(truth + loaded_delays(rng, n)).astype(np.int64)
    model = ClockModel(RATE)
    est = model.run(k, arrival)
    check_physical(est, arrival)
    env = envelope_ms(k, arrival, est, rate_hz)
    assert len(env) >= 75 and env.max() < 5.0, env.max()
    assert env.min() >= 0.0
    settled = int(20 * rate_hz)
    assert jitter_p99_ms(est, settled) < 0.05
    assert model.anchors == 1
    assert model.rate_hz == pytest.approx(rate_hz, rel=2e-4)
    note = model.rate_note()
    off = 100 * (rate_hz / RATE - 1)
    assert note == (f"the board samples at {rate_hz:.4g} Hz, {abs(off):.2f} % "
                    f"{'faster' if off > 0 else 'slower'} than its nominal 20 Hz (measured "
                    "from its counter against the host's clock); log times follow it")
    assert model.rate_note() is None                  # said once


def test_a_board_within_a_thousandth_of_nominal_is_not_reported():
    rng = np.random.default_rng(8)
    k, truth, arrival = board(int(60 * RATE), -500e-6, rng)
    model = ClockModel(RATE)
    model.run(k, arrival)
    assert model.rate_hz == pytest.approx(RATE / (1 - 500e-6), rel=1e-4)     # 20.01 Hz
    assert model.rate_note() is None


def test_a_board_beyond_the_slope_bounds_is_reanchored_when_the_envelope_drifts_away():
    """6 % slow: the slope is clamped at its bound, the arrivals drift above the line;
    the model re-anchors by itself instead of letting the lag grow."""
    rng = np.random.default_rng(9)
    rate_hz = RATE * 0.94
    n = int(60 * rate_hz)
    k = np.arange(n)
    arrival = np.round(T0_NS + k * 1e9 / rate_hz + D_MIN_NS
                       + loaded_delays(rng, n)).astype(np.int64)
    model = ClockModel(RATE)
    est = model.run(k, arrival)
    check_physical(est, arrival)
    assert model.anchors > 2
    env = envelope_ms(k, arrival, est, rate_hz)     # bounded (three buckets of lag at
    assert env.max() < 3 * P_NS / 1e6                # most), not 1.5 s after a minute
    assert env[-20:].max() <= env[:30].max() + 10.0


def test_a_backlog_read_at_once_is_stamped_at_the_boards_period():
    """A replug's burst (frames the adapter kept, read within microseconds): stamped at
    the board's period back from the newest, not 0.03 ms apart."""
    rng = np.random.default_rng(10)
    rate_hz = 19.6
    k = np.arange(int(40 * rate_hz))
    arrival = np.round(T0_NS + k * 1e9 / rate_hz + D_MIN_NS
                       + loaded_delays(rng, len(k))).astype(np.int64)
    model = ClockModel(RATE)
    before = model.run(k, arrival)
    model.reset()                                           # the driver: a replug
    kb = k[-1] + 60 + np.arange(40)                         # 40 frames buffered meanwhile
    ab = int(arrival[-1] + 5e9) + np.arange(40) * 30_000    # read 30 us apart
    stamps = np.array(model.update_burst(kb.tolist(), ab.tolist()))
    check_physical(np.concatenate([before, stamps]), np.concatenate([arrival, ab]))
    steps = np.diff(stamps) / 1e6
    assert np.allclose(steps, 1e3 / rate_hz, atol=0.05), steps   # the measured period
    assert stamps[-1] == ab[-1]                                   # the newest at its arrival


def test_a_bad_rate_is_refused():
    with pytest.raises(ValueError, match="rate_hz"):
        ClockModel(0.0)


# -- in the driver base: every driver's samples carry the estimated instant -------------

import os
import threading
import time
import tty

from drivers.base import Frame, open_driver
from drivers.framing import encode_binary


def test_sim_samples_carry_the_instant_and_the_delay():
    with open_driver({"name": "sim", "seed": 2, "rate_hz": 200.0}) as drv:
        got = []
        for _ in range(200):
            before = time.monotonic_ns()
            s = drv.read(1.0)
            after = time.monotonic_ns()
            got.append((before, s, after))
    t = np.array([s.t_mono_ns for _, s, _ in got])
    assert np.all(np.diff(t) >= 0)
    for before, s, after in got:
        assert s.delay_ns >= 0 and s.arrival_mono_ns <= after
        assert s.arrival_wall_ns - s.arrival_mono_ns == s.t_wall_ns - s.t_mono_ns
    assert drv.clock.anchors == 1


def test_serial_reanchors_after_a_board_restart_and_after_a_silence():
    """A board on a real pty (frames written by the test): seq counts up, jumps back
    to 0 (a restart: the base sees the jump and re-anchors the clock), then goes silent
    for 1.5 s (re-anchored again)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    rate = 50.0
    plan = ([(k, 0.0) for k in range(40)] + [(k, 0.3 if k == 0 else 0.0) for k in range(40)]
            + [(40 + k, 1.5 if k == 0 else 0.0) for k in range(40)])

    def play() -> None:
        t = time.monotonic()
        for seq, pause in plan:
            t += pause + 1 / rate
            time.sleep(max(0.0, t - time.monotonic()))
            os.write(master, encode_binary(Frame((1, 2, 3, 4), seq, 0)))

    with open_driver({"name": "serial", "port": port, "rate_hz": rate}) as drv:
        player = threading.Thread(target=play, daemon=True)
        player.start()
        got = [drv.read(3.0) for _ in plan]
        player.join(5.0)
        events = [e.message for e in drv.pop_events()]
    os.close(master)
    os.close(slave)
    assert None not in got and [s.seq for s in got] == [seq for seq, _ in plan]
    assert drv.clock.anchors == 3
    assert any("seq jumped from 39 to 0" in m for m in events)
    t = np.array([s.t_mono_ns for s in got])
    assert np.all(np.diff(t) >= 0) and all(s.delay_ns >= 0 for s in got)
    # each stretch is on its own schedule: the restart's and the silence's pauses show
    # (less what a write of the test's player that came late takes off them)
    assert np.diff(t)[39] > 0.15e9 and np.diff(t)[79] > 1.2e9


def test_a_serial_board_at_19_6_hz_through_the_emulator_is_followed():
    """The done-when, end to end: the emulator on a real pty sends at 19.6 Hz, the driver
    is told 20 Hz. The lower envelope of arrival minus log time stays within 5 ms after
    the first 10 s, and the journal names the rate measured."""
    import tempfile
    from drivers.emulator import EmulatorProcess
    with tempfile.TemporaryDirectory() as tmp:
        link = f"{tmp}/ttyBOARD"
        with EmulatorProcess(link, ["--framing", "binary", "--rate", "19.6", "--seed", "6"]):
            with open_driver({"name": "serial", "port": link, "rate_hz": 20.0}) as drv:
                got, events = [], []
                end = time.monotonic() + 40.0
                while time.monotonic() < end:
                    got.append(drv.read(0.25))
                    events += [e.message for e in drv.pop_events()]
                anchors = drv.clock.anchors
    samples = [s for s in got if s is not None]
    idx = np.cumsum([s.gap + 1 for s in samples])             # gaps counted
    arr = np.array([s.arrival_mono_ns for s in samples])
    est = np.array([s.t_mono_ns for s in samples])
    check_physical(est, arr)
    env = envelope_ms(idx, arr, est, 19.6)
    assert len(env) >= 25 and env.max() < 5.0, env
    assert anchors == 1
    rate = [m for m in events if m.startswith("the board samples at")]
    assert len(rate) == 1 and "19.6 Hz, 2.00 % slower than its nominal 20 Hz" in rate[0], rate


def test_a_backlog_after_a_pause_in_reading_is_stamped_at_the_boards_period():
    """The reader pauses 2 s (frames pile up in the pty); the first one it reads then
    is more than a second after the last (a re-anchor), and the ones waiting with it
    are stamped at the board's period, not microseconds apart."""
    import tempfile
    from drivers.emulator import EmulatorProcess
    with tempfile.TemporaryDirectory() as tmp:
        link = f"{tmp}/ttyBOARD"
        with EmulatorProcess(link, ["--framing", "binary", "--rate", "20", "--seed", "6"]):
            with open_driver({"name": "serial", "port": link, "rate_hz": 20.0}) as drv:
                got = []
                end = time.monotonic() + 12.0
                while time.monotonic() < end:
                    s = drv.read(0.25)
                    if s is not None:
                        got.append(s)
                anchors = drv.clock.anchors       # 1, or more if the machine stalled us
                time.sleep(2.0)
                cut = len(got)
                while len(got) < cut + 60:
                    s = drv.read(1.0)
                    assert s is not None
                    got.append(s)
                assert drv.clock.anchors == anchors + 1        # the pause: one re-anchor
    t = np.array([s.t_mono_ns for s in got])
    arr = np.array([s.arrival_mono_ns for s in got])
    check_physical(t, arr)
    backlog = np.flatnonzero(np.diff(arr[cut:]) < 5e6)        # read within 5 ms of another
    assert len(backlog) >= 30                                 # about 40 frames piled up
    steps = np.diff(t[cut:])[backlog] / 1e6
    assert np.all(np.abs(steps - 50.0) < 2.0), steps
