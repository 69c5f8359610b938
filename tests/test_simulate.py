"""The simulated shoulder: workspace, noise, quantisation, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from calib import kinematics as K
from calib.sensors import lengths_from_counts
from calib.simulate import (TABLE1_TRUTH, SimulatedShoulder, parse_truth, reachable, simulate)


@pytest.fixture(scope="module")
def session(table1_model):
    return simulate(table1_model, 600, seed=11)


def test_motion_stays_in_the_reachable_workspace(session, table1_model):
    m = table1_model
    assert reachable(m, session.R_true, margin_mm=0.0).all()
    zyz = K.to_zyz_deg(session.R_true)
    assert zyz[:, 1].max() <= m.tilt_max_deg
    lo, hi = m.leg_length_mm
    assert lo <= session.lengths_mm.min() and session.lengths_mm.max() <= hi
    # the operator really covers it: large tilts and both swivel directions
    swivel = (zyz[:, 0] + zyz[:, 2] + 180) % 360 - 180
    assert zyz[:, 1].max() > 35 and swivel.min() < -60 and swivel.max() > 60


def test_motion_is_hand_speed_and_continuous(session):
    R = session.R_true
    step = Rotation_angle_deg(R[1:], R[:-1])
    assert step.max() < 10.0          # < 200 deg/s at 20 Hz
    assert np.mean(step) > 0.3        # it moves (> 6 deg/s on average)


def Rotation_angle_deg(Ra, Rb):
    c = (np.einsum("nij,nij->n", Ra, Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_counts_carry_40mV_noise_and_12_bit_quantisation(session, table1_model):
    c = session.counts
    assert c.dtype.kind == "i" and c.min() > 0 and c.max() < 4095
    err = lengths_from_counts(c, table1_model) - session.lengths_mm
    # 40 mV at 3.75 mm/V: 0.15 mm, plus quantisation (0.018 mm rms)
    assert np.allclose(err.std(axis=0), 0.151, rtol=0.05)
    assert abs(err.mean()) < 0.01


def test_rate_and_times(session):
    assert len(session.t_s) == 600 * 20
    assert np.allclose(np.diff(session.t_s), 0.05)


def test_deterministic_with_a_seed(table1_model):
    a = simulate(table1_model, 30, seed=5)
    b = simulate(table1_model, 30, seed=5)
    c = simulate(table1_model, 30, seed=6)
    assert (a.counts == b.counts).all()
    assert not (a.counts == c.counts).all()
    # streaming in blocks gives the same samples as one block
    s = SimulatedShoulder(table1_model, seed=5)
    parts = np.concatenate([s.take(100).counts, s.take(350).counts, s.take(150).counts])
    assert (parts == a.counts).all()


def test_truth_overrides_a_replaced_sensor(model):
    truth = parse_truth("d03=98.3,S3=3.731")
    assert truth == {"d03": 98.3, "S3": 3.731}
    s = simulate(model, 60, truth=truth, seed=2)
    assert s.truth.values["d03"] == 98.3 and s.truth.values["S3"] == 3.731
    d = lengths_from_counts(s.counts, s.truth)
    assert abs(np.mean(d[:, 2] - s.lengths_mm[:, 2])) < 0.02


@pytest.mark.parametrize("bad, msg", [("d03", "NAME=VALUE"), ("d03=x", "not a number"),
                                      ("q9=1", "unknown parameter")])
def test_bad_truth_is_named(bad, msg):
    with pytest.raises(ValueError, match=msg):
        parse_truth(bad)


def test_table1_truth_is_the_closed_loop_column():
    assert TABLE1_TRUTH == {"d01": 96.8, "d02": 98.8, "d03": 94.6, "d04": 99.6,
                            "A1x": 69.0, "A2x": -28.9, "A2y": 62.2}


def test_pose_generation_ends_with_a_clear_error_when_no_pose_is_reachable(table1_model):
    # gains of 0.01 mm/V: every pose saturates the converter; this used to loop for ever
    from calib.simulate import random_poses
    tiny = table1_model.with_values({g: 0.01 for g in ("S1", "S2", "S3", "S4")})
    with pytest.raises(ValueError, match=r"no reachable workspace: 0 of 50 poses reachable "
                                         r"in \d+ random orientations"):
        random_poses(tiny, 50, np.random.default_rng(0))
    R = random_poses(table1_model, 50, np.random.default_rng(0))     # and the usual case
    assert R.shape == (50, 3, 3) and reachable(table1_model, R).all()
