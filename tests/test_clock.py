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
