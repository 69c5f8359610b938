"""The simulator's task motion (a robot's repeated cycle through waypoints) beside the
hand motion, and the sim driver's ``motion`` and ``waypoints`` keys."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from calib import kinematics
from calib.guide import PoseGuide, tilt_direction_swivel
from calib.model import default_model
from calib.simulate import TASK_WAYPOINTS, SimulatedShoulder, TaskMotion, orientations
from daq.cli.main import main as daqctl
from drivers.base import DriverConfigError, open_driver


@pytest.fixture(scope="module")
def model():
    return default_model()


def _angle_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Rotation angle between orientations (N, 3, 3) and (3, 3), degrees."""
    c = (np.einsum("nij,ij->n", A, B) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def test_the_task_stays_on_the_arcs_between_its_waypoints(model):
    w = np.array(TASK_WAYPOINTS)
    motion = TaskMotion(model, 20.0)
    lead = len(motion.lead_in)
    R = SimulatedShoulder(model, seed=1, motion="task").take(lead + 3 * len(motion.cycle)).R_true
    R = R[lead:]
    W = orientations(w)
    # on the geodesic from one waypoint to the next: angle(a, x) + angle(x, b) = angle(a, b)
    excess = np.full(len(R), np.inf)
    for i in range(len(w)):
        a, b = W[i], W[(i + 1) % len(w)]
        ab = _angle_deg(a[None], b)[0]
        excess = np.minimum(excess, _angle_deg(R, a) + _angle_deg(R, b) - ab)
    assert excess.max() < 1e-6
    tilt, _, swivel = tilt_direction_swivel(R)
    assert tilt.max() <= w[:, 0].max() + 1e-9        # never tilts beyond its waypoints
    assert swivel.min() >= w[:, 2].min() - 1.0 and swivel.max() <= w[:, 2].max() + 1.0


def test_the_task_repeats_and_covers_only_part_of_the_workspace(model):
    motion = TaskMotion(model, 20.0)
    n = len(motion.cycle)
    task = SimulatedShoulder(model, seed=2, motion="task").take(len(motion.lead_in) + 4 * n)
    R = task.R_true[len(motion.lead_in):]
    np.testing.assert_array_equal(R[:n], R[n:2 * n])
    np.testing.assert_array_equal(R[:n], R[3 * n:])
    assert not np.array_equal(task.counts[-n:], task.counts[-2 * n:-n])  # fresh noise
    hand = SimulatedShoulder(model, seed=2).take(len(task.t_s))
    covered = []
    for s in (task, hand):
        g = PoseGuide(model, "offsets")
        g.add(s.counts)
        covered.append(g.state().coverage)
    assert covered[0] < 0.5 * covered[1], covered


def test_the_default_is_the_hand_motion_byte_for_byte(tmp_path, capsys):
    # the digest of `daqctl simulate --seconds 120 --seed 7` written before the task
    # motion existed (commit ec67896): the default motion, noise and file are unchanged
    out = tmp_path / "s.csv"
    assert daqctl(["simulate", "--seconds", "120", "--seed", "7", "--out", str(out)]) == 0
    assert hashlib.sha256(out.read_bytes()).hexdigest() == (
        "4bcae3c1c7362b70c46e8d1a5971de03608186f9370d1712c057a652d70ed7fe")
    model = default_model()
    a = SimulatedShoulder(model, seed=3).take(500)
    b = SimulatedShoulder(model, seed=3, motion="hand").take(500)
    c = SimulatedShoulder(model, seed=3, motion="task").take(500)
    np.testing.assert_array_equal(a.counts, b.counts)
    assert not np.array_equal(a.R_true, c.R_true)


def test_waypoints_outside_the_workspace_are_refused_naming_them(model):
    with pytest.raises(ValueError, match=r"waypoints\[1\] \(tilt 60, direction 0, swivel 0\): "
                                         r"outside the reachable workspace"):
        TaskMotion(model, 20.0, [[10, 0, 0], [60, 0, 0]])
    with pytest.raises(ValueError, match=r"waypoints\[0\] to waypoints\[1\]: the move between "
                                         r"them leaves the reachable workspace"):
        TaskMotion(model, 20.0, [[18, 88, 61], [33, 122, 2]])
    with pytest.raises(ValueError, match="at least two"):
        TaskMotion(model, 20.0, [[10, 0, 0]])


def test_the_sim_driver_streams_the_task(model):
    table = {"name": "sim", "seed": 4, "realtime": False, "motion": "task",
             "waypoints": [[10, 0, 0], [25, 90, 20], [20, 200, -30]]}
    with open_driver(table) as drv:
        got = np.array([drv.read(1.0).counts for _ in range(300)])
        assert drv.describe() == "sim seed=4 rate=20 Hz task motion"
    expect = SimulatedShoulder(model, seed=4, motion="task",
                               waypoints=table["waypoints"]).take(300).counts
    np.testing.assert_array_equal(got, expect)
    with open_driver({"name": "sim", "seed": 4, "realtime": False, "motion": "task"}) as drv:
        first = drv.read(1.0).counts
    assert first == tuple(SimulatedShoulder(model, seed=4, motion="task").take(1).counts[0])


@pytest.mark.parametrize("extra, message", [
    ({"motion": "walk"}, r"^driver\.motion: 'walk' is not a motion \(expected one of: hand, task\)$"),
    ({"motion": 1}, r"^driver\.motion: expected a string, got 1$"),
    ({"waypoints": [[10, 0, 0], [20, 0, 0]]}, r'^driver\.waypoints: only with motion = "task"$'),
    ({"motion": "task", "waypoints": [[10, 0, 0]]},
     r"^driver\.waypoints: expected at least two waypoints, got 1$"),
    ({"motion": "task", "waypoints": [[10, 0, 0], [20, 0]]},
     r"^driver\.waypoints\[1\]: expected \[tilt, direction, swivel\] in degrees, got \[20, 0\]$"),
    ({"motion": "task", "waypoints": [[10, 0, 0], [20, 0, True]]},
     r"^driver\.waypoints\[1\]: expected \[tilt, direction, swivel\]"),
    ({"motion": "task", "waypoints": [[10, 0, 0], [60, 0, 0]]},
     r"^driver\.waypoints\[1\] \(tilt 60, direction 0, swivel 0\): outside the reachable"),
    ({"motion": "task", "waypoints": "home"}, r"^driver\.waypoints: expected a list, got 'home'$"),
])
def test_bad_motion_keys_are_one_line_naming_the_key(extra, message):
    with pytest.raises(DriverConfigError, match=message) as info:
        open_driver({"name": "sim", **extra})
    assert "\n" not in str(info.value)


def test_waypoints_are_checked_under_the_true_model():
    # LVDT 4's offset 23 mm off: its leg leaves its stroke tilting 35 deg toward it
    w = [[10, 0, 0], [35, 180, 0]]
    open_driver({"name": "sim", "motion": "task", "waypoints": w}).close()
    with pytest.raises(DriverConfigError, match=r"^driver\.waypoints\[1\] \(tilt 35"):
        open_driver({"name": "sim", "motion": "task", "waypoints": w,
                     "truth": {"d04": 120.0}})


def test_orientations_match_the_guides_angles():
    rows = np.array([[0.0, 0.0, 0.0], [30.0, 60.0, 40.0], [25.0, 130.0, -20.0]])
    tilt, direction, swivel = tilt_direction_swivel(orientations(rows))
    np.testing.assert_allclose(tilt, rows[:, 0], atol=1e-9)
    np.testing.assert_allclose(direction[1:], rows[1:, 1], atol=1e-9)
    np.testing.assert_allclose(swivel, rows[:, 2], atol=1e-9)
    assert np.allclose(kinematics.from_zyz_deg(np.array([[60.0, 30.0, -20.0]])),
                       orientations(np.array([[30.0, 60.0, 40.0]])))
