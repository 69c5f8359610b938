"""Data gates: dead, stuck, saturated, faulted channels, too few poses, too little motion."""

from __future__ import annotations

import numpy as np
import pytest

from calib import kinematics
from calib.model import default_model
from calib.quality import QualityLimits, check_samples, distinct_poses, required_poses
from calib.sensors import volts_from_lengths, volts_to_counts
from calib.simulate import simulate

#: The converter's top count, from the model.
TOP = default_model().counts_max


@pytest.fixture(scope="module")
def counts(model):
    return simulate(model, 60.0, seed=11).counts


def _kinds(report):
    return [(p.kind, p.lvdt) for p in report.problems]


def test_a_good_session_passes(counts):
    r = check_samples(counts, counts_max=TOP, n_params=7)
    assert r.ok and r.summary() == "" and r.warnings == ()
    assert r.usable.all() and r.samples == len(counts)
    assert r.poses >= r.poses_required == required_poses(7)
    assert [c.lvdt for c in r.channels] == [1, 2, 3, 4]
    d = r.to_dict()
    assert d["ok"] is True and d["problems"] == [] and len(d["channels"]) == 4


def test_dead_channel_is_named_with_its_numbers(counts):
    c = counts.copy()
    c[:, 2] = 2047
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert _kinds(r) == [("dead", 3)]
    msg = r.problems[0].message
    assert msg.startswith("LVDT 3 is dead: all 1200 samples within 0 counts (2047..2047) "
                          "while LVDT ") and " moved over " in msg
    # noise of one count is still no signal
    c[:, 2] = 2047 + (np.arange(len(c)) % 2)
    assert _kinds(check_samples(c, counts_max=TOP, n_params=4)) == [("dead", 3)]


def test_stuck_channel(counts):
    c = counts.copy()
    c[: len(c) // 2, 1] = 1234                     # stuck for the first half
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert _kinds(r) == [("stuck", 2)]
    msg = r.problems[0].message
    assert msg.startswith("LVDT 2 is stuck: 50.0 % of samples read exactly 1234 counts while "
                          "another LVDT moved over ") and msg.endswith("(limit 25.0 %)")
    assert r.problems[0].values["value"] == 1234


def test_saturated_channel_refused_and_a_few_clipped_samples_left_out(counts):
    c = counts.copy()
    c[::5, 3] = 4095                               # 20 %
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert _kinds(r) == [("saturated", 4)]
    assert "LVDT 4 is saturated: 20.0 % of samples at 0 or 4095 (limit 10.0 %)" \
        == r.problems[0].message

    c = counts.copy()
    c[::100, 0] = 0                                # 1 %: tolerated, but not fitted
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert r.ok
    assert r.usable.sum() == len(c) - len(c[::100])
    assert not r.usable[::100].any()
    assert "left out 12 of 1200 samples" in r.warnings[0]


def test_fault_bits_name_the_channel(counts):
    status = np.zeros(len(counts), dtype=np.int64)
    status[::20] |= 0b0100                         # LVDT 3, 5 %
    r = check_samples(counts, counts_max=TOP, n_params=4, status=status)
    assert _kinds(r) == [("fault", 3)]
    assert "LVDT 3 reports a fault (status bit 2) in 5.0 % of samples" in r.problems[0].message
    status[:] = 0
    status[::100] = 0b0001                         # 1 %: left out
    r = check_samples(counts, counts_max=TOP, n_params=4, status=status)
    assert r.ok and (~r.usable).sum() == 12


def test_too_few_samples(counts):
    r = check_samples(counts[:15], counts_max=TOP, n_params=7)
    assert ("samples", None) in _kinds(r)
    assert "too few samples: 15 usable, need at least 17 for 7 parameters" in r.summary()


def test_too_few_distinct_poses(model):
    """Many samples, but the shoulder rested at three poses only."""
    R = kinematics.from_zyz_deg(np.array([[0, 0, 0], [30, 30, -30], [-120, 40, 120]]))
    d = kinematics.inverse_kinematics(model.geometry(), np.repeat(R, 200, axis=0))
    rng = np.random.default_rng(1)
    c = volts_to_counts(volts_from_lengths(d, model) + rng.normal(0, 0.04, d.shape), model)
    r = check_samples(c, counts_max=TOP, n_params=7)
    assert ("poses", None) in _kinds(r)
    p = next(p for p in r.problems if p.kind == "poses")
    assert p.values["poses"] < p.values["required"] == 17
    assert f"too few distinct poses: {r.poses} among 600 samples" in p.message


def test_too_little_motion(model):
    """The operator barely moved: a few degrees around home."""
    sim = simulate(model, 60.0, seed=2)
    zyz = kinematics.to_zyz_deg(sim.R_true) * np.array([1.0, 0.05, 1.0])
    zyz[:, 2] = -zyz[:, 0]                        # no swivel either
    d = kinematics.inverse_kinematics(model.geometry(), kinematics.from_zyz_deg(zyz))
    c = volts_to_counts(volts_from_lengths(d, model), model)
    r = check_samples(c, counts_max=TOP, n_params=4)
    motion = [p for p in r.problems if p.kind == "motion"]
    assert len(motion) == 1
    assert motion[0].message.startswith("too little motion: LVDT ")
    assert "need 410 (10.0 % of the A/D range)" in motion[0].message
    assert check_samples(sim.counts, counts_max=TOP, n_params=4).ok


def test_distinct_poses_follow_the_motion():
    rest = np.full((50, 4), 2000) + np.random.default_rng(0).integers(-25, 26, (50, 4))
    c = np.concatenate([rest, rest + [0, 0, 300, 0], rest])
    assert distinct_poses(c, 64) == 3               # rest, moved, back (a revisit counts)
    ramp = np.column_stack([np.arange(0, 1000, 10)] * 4)
    assert distinct_poses(ramp, 64) == 1000 // 70 + 1
    assert distinct_poses(np.empty((0, 4), dtype=int)) == 0


def test_limits_are_parameters(counts):
    c = counts.copy()
    c[: len(c) // 5, 0] = 999                      # 20 %: below the default stuck limit
    assert check_samples(c, counts_max=TOP, n_params=4).ok
    strict = QualityLimits(stuck_fraction=0.1)
    assert _kinds(check_samples(c, counts_max=TOP, n_params=4, limits=strict)) == [("stuck", 1)]


def test_bad_arguments(counts):
    with pytest.raises(ValueError, match=r"counts: expected shape \(N, 4\)"):
        check_samples(counts[:, :3], counts_max=TOP, n_params=4)
    with pytest.raises(ValueError, match="status: expected shape"):
        check_samples(counts, counts_max=TOP, n_params=4, status=np.zeros(3))
    with pytest.raises(ValueError, match="n_params"):
        check_samples(counts, counts_max=TOP, n_params=0)
    r = check_samples(np.empty((0, 4), dtype=int), counts_max=TOP, n_params=4)
    assert _kinds(r) == [("samples", None)]


def test_consistency_of_a_calibrated_model(model):
    """The right model makes the four LVDTs agree to the A/D noise; a wrong gain does not."""
    from calib.quality import check_consistency
    sim = simulate(model, 30.0, seed=12, truth={"d03": 100.7})
    right = check_consistency(sim.counts, model.with_values({"d03": 100.7}))
    assert 0.9 < right.rms_sigma < 1.1 and right.flagged == 0 and right.samples == 600
    assert right.rms_mm == pytest.approx(right.rms_sigma * model.noise_mm[0])
    wrong_offset = check_consistency(sim.counts, model)             # 3.7 mm off on LVDT 3
    assert wrong_offset.flagged > 300
    wrong_gain = check_consistency(sim.counts, model.with_values({"d03": 100.7, "S3": 3.3}))
    assert wrong_gain.rms_sigma > 2 * right.rms_sigma or wrong_gain.flagged > 30


def test_rest_on_a_quiet_converter_is_not_a_stuck_channel(model):
    """No A/D noise and a minute at rest: every channel repeats one value half the time,
    but they all hold still together, so the shoulder rested; nothing is stuck."""
    sim = simulate(model, 60.0, seed=13, noise_V_rms=0.0)
    rest = np.repeat(sim.counts[:1], len(sim.counts), axis=0)
    c = np.concatenate([rest, sim.counts])
    assert max(np.unique(c[:, j], return_counts=True)[1].max() for j in range(4)) > 0.5 * len(c)
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert r.ok, r.summary()
    c[len(rest):len(rest) + 900, 2] = 1234        # now LVDT 3 sticks while the others move
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert _kinds(r) == [("stuck", 3)]
    assert "while another LVDT moved over" in r.problems[0].message


def test_a_resting_arm_on_a_quiet_converter_is_too_little_motion_not_dead(model):
    c = np.repeat(simulate(model, 1.0, seed=14, noise_V_rms=0.0).counts[:1], 500, axis=0)
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert [p.kind for p in r.problems] == ["poses", "motion"]
    assert "too little motion: LVDT 1, 2, 3, 4 span 0, 0, 0, 0 counts" in r.summary()


def test_a_channel_that_only_shows_noise_while_the_others_move(model):
    """A detached core or an open input: noise of a few counts, no motion."""
    sim = simulate(model, 60.0, seed=15)
    c = sim.counts.copy()
    c[:, 0] = 2048 + np.random.default_rng(3).integers(-12, 13, len(c))
    r = check_samples(c, counts_max=TOP, n_params=4)
    assert _kinds(r) == [("unresponsive", 1)]
    msg = r.problems[0].message
    assert msg.startswith("LVDT 1 does not follow the motion: it spans ")
    assert "a detached core or a broken cable?" in msg
