"""Autonomous calibration (calib.auto): the collector's ageing, the proposer's verdicts,
and bench/bench_auto.py in its short setting (the drift watch and the auto-calibrator
over simulated task motion)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import recalibrate
from calib.auto import MAX_WAIT_S, RETRY_S, AutoCalibrator, PoseCollector, Suspect, propose
from calib.model import default_model
from calib.simulate import SimulatedShoulder

from bench import bench_auto

NS = 50_000_000                      # 20 Hz
SUSPECT_2 = {"status": "suspect", "suspect_lvdt": 2, "effect": "offset", "z": 30.0,
             "estimate_mm": 0.6, "calibration": "v6"}


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def active(model):
    return bench_auto.calibration_v1(model)


def _stream(auto, sim, seconds, k0=0):
    """Feed ``seconds`` of ``sim`` a second at a time; the first outcome and the next k."""
    k = k0
    for _ in range(int(seconds)):
        c = sim.take(20).counts
        out = auto.add(c, (k + np.arange(20)) * NS)
        k += 20
        if out is not None:
            return out, k
    return None, k


def test_ageing_removes_the_oldest_poses_first_whatever_their_worth(model):
    c = PoseCollector(model, capacity=300, window_s=60.0)
    hand = SimulatedShoulder(model, seed=1).take(1200)         # 60 s, informative
    c.add(hand.counts[:600], np.arange(600) * NS)
    assert c.kept == 300 and c.aged == 0
    kept_early = c.t_ns.copy()
    # 40 s later, poses at rest (worth far less than the hand's): the hand's poses older
    # than 60 s before the newest leave, the rest stay, the newcomers fill the gaps
    rest = np.repeat(hand.counts[:1], 200, axis=0)
    t_rest = (1400 + np.arange(200)) * NS
    c.add(rest, t_rest)
    cutoff = t_rest[-1] - 60 * 1_000_000_000
    assert c.aged == np.count_nonzero(kept_early < cutoff) > 0
    assert c.t_ns.min() >= cutoff
    assert set(kept_early[kept_early >= cutoff]) <= set(c.t_ns)  # the younger hand poses stay
    assert np.all(np.diff(c.t_ns) > 0) and c.kept <= 300
    # and when the window has passed over all of them, only the newest remain
    c.add(rest[:20], (1400 + 2000 + np.arange(20)) * NS)
    assert c.t_ns.min() >= (3400 - 1200) * NS


def test_forget_before_and_a_full_set_that_identifies_nothing(model):
    c = PoseCollector(model, capacity=50)
    still = np.repeat(SimulatedShoulder(model, seed=2).take(1).counts, 120, axis=0)
    c.add(still, np.arange(120) * NS)            # one pose: never identifies the offsets
    assert c.kept == 50 and list(c.t_ns) == list(np.arange(70, 120) * NS)   # the newest
    assert c.forget_before(100 * NS) == 30 and c.t_ns.min() == 100 * NS


def test_suspect_from_the_watchs_verdict():
    assert Suspect.from_verdict(SUSPECT_2) == Suspect(2, "offset", "v6", 30.0, 0.6)
    assert Suspect.from_verdict(SUSPECT_2).param == "d02"
    assert Suspect.from_verdict({**SUSPECT_2, "effect": "gain"}).param == "S2"
    assert Suspect.from_verdict({**SUSPECT_2, "status": "ok"}) is None
    assert Suspect.from_verdict({**SUSPECT_2, "suspect_lvdt": None, "effect": None}) is None
    with pytest.raises(ValueError, match="lvdt"):
        Suspect(5)


def test_a_slip_of_lvdt_2_is_proposed_from_task_motion_alone(model):
    auto = AutoCalibrator(model, "v6", active_std={"d02": 0.02})
    before = SimulatedShoulder(model, seed=3, motion="task")
    out, k = _stream(auto, before, 60)
    assert out is None                              # no verdict: no fit
    after = SimulatedShoulder(model.with_values({"d02": 97.6}), seed=4, motion="task")
    auto.on_verdict(SUSPECT_2, k * NS)
    verdict_ns = k * NS
    out, k = _stream(auto, after, 240, k)
    assert out is not None and out.status == "proposed", out and out.message()
    assert out.param == "d02" and out.suspect.lvdt == 2
    assert out.std <= 0.1 and abs(out.value - 97.6) <= 3 * out.std
    assert out.z == pytest.approx(out.change / np.hypot(out.std, 0.02))
    assert out.t_ns.min() >= verdict_ns          # only poses taken since the verdict
    assert len(out.rows) >= 20 and max(out.rows) < len(out.counts)
    assert out.plausible() and not out.plausible(bound_mm=0.3)
    line = out.message(7)
    assert line.startswith(f"v7 proposed: d02 +{out.change:.2f} +- {out.std:.2f} mm since v6 "
                           "(LVDT 2 slipped?)")
    assert line.endswith("; accept with daqctl calib accept 7") and "\n" not in line
    ev = json.loads(json.dumps(out.evidence()))            # provenance: plain JSON
    assert ev["param"] == "d02" and ev["poses"] == len(out.counts) and ev["rows"] == list(out.rows)
    assert ev["value"] == out.value and ev["z"] == out.z and ev["verdict"]["calibration"] == "v6"
    # the session of the proposal reproduces it (what `recalibrate --from` would run)
    assert out.recalibrate_args == ("--params", "d02", "--gains", "S2=3.75")
    again = recalibrate(out.counts, model, "d02", gains={"S2": 3.75})
    assert again.parameters["d02"] == out.value and again.std["d02"] == out.std_fit
    assert out.std == out.std_fit          # only d02 has an active 1-sigma: nothing held adds
    assert out.parameters["S2"] == 3.75 and out.decision.identified == ("d02",)
    # one outcome per parameter under one calibration, until a new one is in force
    auto.on_verdict(SUSPECT_2)
    assert auto.pending is None and _stream(auto, after, 30, k)[0] is None
    auto.activate(model.with_values(out.parameters), "v7")
    assert auto.pending is None and auto.decided == {}


def test_the_held_parameters_own_1_sigma_widens_the_proposals(model):
    sim = SimulatedShoulder(model.with_values({"d02": 97.6}), seed=9, motion="task")
    s = sim.take(600)
    t = np.arange(600) * NS
    alone = propose(s.counts, t, model, "v6", Suspect(2), active_std={"d02": 0.02})
    held = propose(s.counts, t, model, "v6", Suspect(2),
                   active_std={"d01": 0.03, "d02": 0.02, "d03": 0.03, "d04": 0.03})
    assert alone.value == held.value and alone.std_fit == held.std_fit == alone.std
    # d03's and d01's patterns resemble d02's: their 0.03 mm spread into the fit of d02
    assert held.std > 1.5 * held.std_fit and abs(held.z) < abs(alone.z)
    assert held.evidence()["std_fit"] == held.std_fit and f"+- {held.std:.2f} mm" in held.message(7)


def test_no_slip_no_proposal_even_when_the_watch_names_one(model):
    auto = AutoCalibrator(model, "v6", active_std={"d02": 0.02})
    sim = SimulatedShoulder(model, seed=5, motion="task")
    _, k = _stream(auto, sim, 30)
    auto.on_verdict(SUSPECT_2, k * NS)              # a false alarm
    out, _ = _stream(auto, sim, 240, k)
    assert out is not None and out.status == "unchanged", out and out.message()
    assert abs(out.z) <= 3 and not out.parameters == {}
    assert "the drift watch's alarm is not confirmed" in out.message()


def test_a_verdict_under_another_calibration_or_an_ok_starts_nothing(model):
    auto = AutoCalibrator(model, "v6")
    sim = SimulatedShoulder(model, seed=6, motion="task")
    _, k = _stream(auto, sim, 5)
    auto.on_verdict({**SUSPECT_2, "calibration": "v5"})
    assert auto.pending is None
    auto.on_verdict(SUSPECT_2)
    assert auto.pending is not None and auto.status()["pending"]["param"] == "d02"
    auto.on_verdict({"status": "ok", "suspect_lvdt": None, "effect": None})
    assert auto.pending is None


def test_poses_that_cannot_tell_the_lvdts_apart_give_no_proposal_but_advice(model):
    # a task that only swivels upright: LVDT 2's offset fitted alone is well known, but
    # the poses cannot tell it from LVDT 3's (the legs mirror each other)
    truth = model.with_values({"d02": 97.6})
    sim = SimulatedShoulder(truth, seed=7, motion="task",
                            waypoints=[[5, 0, -40], [5, 0, 40]])
    s = sim.take(1200)
    out = propose(s.counts, np.arange(1200) * NS, model, "v6", Suspect(2, calibration="v6"))
    assert out.status == "unidentified" and not out.proposed
    assert "cannot tell LVDT 2's offset from LVDT" in out.reason
    assert out.advice and out.advice.startswith(("tilt", "keep it nearly upright"))
    assert out.message().startswith("no proposal for d02 under v6: ")
    assert out.reason.endswith(f"motion that would settle it: {out.advice}")


def test_a_task_that_cannot_settle_it_is_fitted_when_it_stops_narrowing_then_retried(model):
    auto = AutoCalibrator(model, "v6")
    sim = SimulatedShoulder(model.with_values({"d02": 97.6}), seed=8, motion="task",
                            waypoints=[[5, 0, -40], [5, 0, 40]])
    _, k = _stream(auto, sim, 2)
    auto.on_verdict(SUSPECT_2, k * NS)
    out, k = _stream(auto, sim, 200, k)
    assert out is not None and out.status == "unidentified", out and out.message()
    assert auto.decided["d02"] == ("unidentified", (k - 1) * NS)
    assert (k - 40) / 20 < 0.5 * MAX_WAIT_S             # the plateau, not the last resort
    assert auto.status()["last"]["message"] == out.message()
    auto.on_verdict(SUSPECT_2, k * NS)                  # the same alarm: not at once
    assert auto.pending is None
    auto.on_verdict(SUSPECT_2, k * NS + int(RETRY_S * 1e9))
    assert auto.pending is not None


def test_short_bench_task_motion_slip_and_calm(active):
    """The bench's short setting: the drift watch names the slip and the proposal follows;
    a stretch of task motion with no drift gives none."""
    t, out, before = bench_auto.after_a_change(active, "task", {"d02": 97.6}, seed=11,
                                               limit_s=240)
    assert t is not None and 0 < t <= 240 and out is not None, before
    assert not any(o.proposed for o in before)
    assert out.proposed and out.param == "d02", out.message()
    assert out.std <= 0.1 and abs(out.value - 97.6) <= 3 * out.std
    calm = bench_auto.no_drift(active, "task", hours=0.05, seed=12)
    assert calm["seconds"] == 180 and calm["proposals"] == 0 and calm["outcomes"] == []


def test_the_benchs_lean_chain_gives_the_same_outcome(active, model):
    """The long runs with no drift feed the collector only while a fit is pending: a
    verdict forgets every pose before it, so the outcome is the same to the last digit."""
    got = []
    for lean in (False, True):
        chain = bench_auto.Chain(active, lean)
        before = SimulatedShoulder(model, seed=5, motion="task")
        after = SimulatedShoulder(model.with_values({"d03": 97.3}), seed=6, motion="task")
        for _ in range(60):
            assert chain.second(before.take(20).counts) is None
        for i in range(240):
            out = chain.second(after.take(20).counts)
            if out is not None:
                got.append((i, out.status, out.value, out.std, out.t_ns.tolist()))
                break
    assert len(got) == 2 and got[0] == got[1] and got[0][1] == "proposed"


def test_idle_stride_offers_a_quarter_while_idle_and_changes_no_outcome(active, model):
    """While nothing is pending one sample in IDLE_STRIDE goes to the collector (the
    daemon's CPU: docs/benchmarks.md); every sample once a verdict is pending, and the
    outcome is the one of offering every sample always."""
    got = []
    for stride in (1, 4):
        auto = AutoCalibrator(active.model, active.label, active_std=active.std,
                              idle_stride=stride)
        before = SimulatedShoulder(model, seed=5, motion="hand")
        after = SimulatedShoulder(model.with_values({"d02": 97.6}), seed=6, motion="hand")
        out, k = _stream(auto, before, 30)
        assert out is None
        idle_usable = auto.collector.usable
        auto.on_verdict({**SUSPECT_2, "calibration": active.label}, k * NS)
        out, k = _stream(auto, after, MAX_WAIT_S, k)
        assert out is not None
        got.append((idle_usable, out.status, out.value, out.std, out.t_ns.tolist()))
    (every, *same), (strided, *same4) = got
    assert same == same4 and same[0] == "proposed"
    assert strided == pytest.approx(every / 4, abs=2)
    with pytest.raises(ValueError, match="idle_stride"):
        AutoCalibrator(active.model, active.label, idle_stride=0)
