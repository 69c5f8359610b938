"""daq.scene: the shoulder and the guide as foxglove.SceneUpdate messages. The schema is
Foxglove's published one (npm @foxglove/schemas, pinned in tests/js) and every message
validates against it; every entity is in a frame /shoulder/tf publishes; the legs end
where the kinematics puts the joints and are coloured by the consistency limits; over a
whole simulated guided job the ghost stands in the cell the terminal's "next" names."""

from __future__ import annotations

import json
import subprocess
from typing import Any

import jsonschema
import numpy as np
import pytest

from calib import kinematics
from calib.gates import FLAG_SIGMA, MAX_DISAGREEMENT_SIGMA
from calib.guide import PoseGuide, cell_of
from calib.model import default_model
from calib.sensors import lengths_from_counts, volts_from_lengths, volts_to_counts
from calib.simulate import SimulatedShoulder
from daq import scene
from daq.daemon.calibration_in_force import ActiveCalibration
from daq.daemon.calworker import progress_record
from daq.daemon.derive import derive
from daq.daemon.jobprotocol import JobSpec
from daq.payloads import sample_messages
from support import JS_DIR, js_node, messages, node_summary

MODEL = default_model()
TRUTH = MODEL.with_values({"d03": 100.7, "S3": 3.731})
START = MODEL.with_values({"S3": 3.731})
T_NS = 1_797_000_000_123_456_789


@pytest.fixture(scope="module")
def published() -> dict[str, Any]:
    r = subprocess.run([js_node(), str(JS_DIR / "foxglove-schemas.mjs"), "foxglove.SceneUpdate"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["foxglove.SceneUpdate"]


@pytest.fixture(scope="module")
def validator(published) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(published)


def tf_frames() -> set[str]:
    """The frames the /shoulder/tf payload names, from the payload daqd writes."""
    cal = ActiveCalibration(MODEL, None, "{}", "test")
    counts = SimulatedShoulder(MODEL, seed=0).take(1).counts
    d = derive(cal, counts)[0][0]
    tf = json.loads(sample_messages(1, counts[0], 0, 0, T_NS, d)[2])
    return {tf["parent_frame_id"], tf["child_frame_id"]}


def check(message: dict[str, Any], validator) -> dict[str, Any]:
    """``message`` validates as sent (JSON text) and every entity is in a /shoulder/tf
    frame; returns it as a viewer decodes it."""
    decoded = json.loads(scene.to_bytes(message))
    errors = [f"{list(e.absolute_path)}: {e.message}" for e in validator.iter_errors(decoded)]
    assert not errors, errors[:5]
    frames = tf_frames()
    assert {e["frame_id"] for e in decoded["entities"]} <= frames
    return decoded


def entity(message: dict[str, Any], id: str) -> dict[str, Any]:
    (e,) = [e for e in message["entities"] if e["id"] == id]
    return e


def test_the_channel_schema_is_foxglove_s_published_scene_update(published):
    assert scene.SCENE_UPDATE == published
    for ch in (scene.SCENE_CHANNEL, scene.GUIDE_CHANNEL):
        assert ch.schema_name == "foxglove.SceneUpdate"
    assert (scene.SCENE_CHANNEL.topic, scene.GUIDE_CHANNEL.topic) == ("/shoulder/scene",
                                                                      "/calibration/guide")
    assert {scene.BASE_FRAME, scene.PLATE_FRAME} == tf_frames()


def test_the_static_shoulder_is_the_model_s_geometry_and_stays(validator):
    model = TRUTH.with_values({"A2x": -29.5, "k1": 90.1})        # a calibrated geometry
    msg = check(scene.shoulder_update(model, T_NS, version=7), validator)
    geom = model.geometry()
    base, plate = entity(msg, "base"), entity(msg, "end_plate")
    assert (base["frame_id"], plate["frame_id"]) == ("base", "end_plate")
    for e in (base, plate):
        assert e["lifetime"] == {"sec": 0, "nsec": 0}            # kept until replaced
        assert e["frame_locked"] and {"key": "calibration_version", "value": "7"} in e["metadata"]

    def xyz(p):
        return np.array([p["pose"]["position"][k] for k in "xyz"])

    joints = np.array([xyz(s) for s in base["spheres"][:4]])
    assert np.allclose(joints, geom.A * 1e-3, atol=1e-6)
    assert [t["text"] for t in base["texts"][:4]] == ["A1", "A2", "A3", "A4"]
    assert np.allclose([xyz(s) for s in plate["spheres"]], np.stack([geom.b1, geom.b2]) * 1e-3,
                       atol=1e-6)


def known_pose():
    R = kinematics.from_zyz_deg(np.array([[35.0, 28.0, -20.0]]))
    B, L, d = kinematics.leg_vectors(TRUTH.geometry(), R)
    return R, B[0], d[0]


def leg_points(msg):
    (line,) = entity(msg, "legs")["lines"]
    assert line["type"] == 2                                     # LINE_LIST: A_i, B_j pairs
    return np.array([[p[k] for k in "xyz"] for p in line["points"]]).reshape(4, 2, 3), line


def test_leg_endpoints_are_the_inverse_kinematics_joints(validator):
    R, B, d = known_pose()
    q = kinematics.to_quaternion(R)[0]
    msg = check(scene.legs_update(TRUTH, q.tolist(), d.tolist(), [0.0] * 4, T_NS,
                                  lifetime_s=scene.legs_lifetime_s(scene.RECORDED_LEGS_HZ)),
                validator)
    pts, _ = leg_points(msg)
    geom = TRUTH.geometry()
    assert np.allclose(pts[:, 0], geom.A * 1e-3, atol=1e-6)
    assert np.allclose(pts[:, 1], B[kinematics.LEG_JOINT] * 1e-3, atol=1e-6)
    assert np.allclose(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1), d * 1e-3, atol=2e-6)
    texts = [t["text"] for t in entity(msg, "legs")["texts"]]
    assert texts == [f"{i + 1}: {d[i]:.1f} mm" for i in range(4)]
    assert entity(msg, "legs")["lifetime"] == {"sec": 3, "nsec": 0}


def test_the_live_path_s_legs_end_at_the_true_joints():
    # counts of a known pose through the live derivation: the drawn joints are the true
    # ones within what the A/D quantisation leaves (a few hundredths of a mm)
    R, B, d = known_pose()
    counts = volts_to_counts(volts_from_lengths(d[None], TRUTH), TRUTH)
    v = derive(ActiveCalibration(TRUTH, 1, "{}", "test"), counts)[0][0]
    msg = scene.legs_update(TRUTH, v.quaternion, v.lengths_mm, v.residual_mm, T_NS)
    pts, _ = leg_points(msg)
    assert np.allclose(pts[:, 1], B[kinematics.LEG_JOINT] * 1e-3, atol=5e-5)


def test_the_legs_shares_make_up_the_consistency_residual():
    # under a model 3 mm off in d03 the four LVDTs disagree: the shares the colours
    # judge are the consistency residual's parts (their squares add up to it, in sigma)
    sim = SimulatedShoulder(TRUTH, seed=5).take(100)
    wrong = TRUTH.with_values({"d03": TRUTH.values["d03"] - 3.0})
    rms_noise = np.sqrt(np.mean(wrong.noise_mm ** 2))
    shares = []
    for v in derive(ActiveCalibration(wrong, 1, "{}", "test"), sim.counts)[0]:
        share = scene.leg_share_sigma(v.residual_mm, wrong)
        assert np.isclose(np.sum(share ** 2), (v.consistency_mm / rms_noise) ** 2)
        shares.append(share)
    levels = scene.leg_levels(np.array(shares))
    assert levels.max() >= 1 and levels.min() == 0        # a mis-set LVDT shows, at times


def test_leg_colours_follow_the_consistency_limits(validator):
    assert scene.LEG_LIMITS_SIGMA == (MAX_DISAGREEMENT_SIGMA, FLAG_SIGMA)
    lo, hi = scene.LEG_LIMITS_SIGMA
    R, _, d = known_pose()
    q = kinematics.to_quaternion(R)[0].tolist()
    cases = [([0.0, lo, -0.5 * (lo + hi), hi], [0, 0, 1, 1]),
             ([-hi * 1.01, lo * 1.01, 0.3, -hi * 3], [2, 1, 0, 2])]
    for share, levels in cases:
        residual = np.array(share) * TRUTH.noise_mm
        assert np.allclose(scene.leg_share_sigma(residual, TRUTH), share)
        msg = check(scene.legs_update(TRUTH, q, d.tolist(), residual.tolist(), T_NS), validator)
        _, line = leg_points(msg)
        want = [scene._colour(scene.LEG_COLOURS[v]) for v in levels]
        assert line["colors"][0::2] == line["colors"][1::2] == want
        assert [t["color"] for t in entity(msg, "legs")["texts"]] == want
    assert len(set(scene.LEG_COLOURS)) == 3


def test_due_picks_one_sample_a_period():
    t0 = T_NS - T_NS % 10**9
    t = t0 + np.arange(60) * 50_000_000                        # 3 s at 20 Hz
    assert scene.due(t, 1.0, None) == [0, 20, 40]
    assert scene.due(t[:15], 5.0, None) == [0, 4, 8, 12]
    assert scene.due(t[15:30], 5.0, int(t[12])) == [1, 5, 9, 13]   # across batches
    assert scene.due(t[15:30], 5.0, int(t[16])) == [5, 9, 13]       # drawn already
    # a board's jitter (+-2 ms) does not skip or double a period
    jittered = t + np.random.default_rng(0).integers(-2_000_000, 2_000_000, len(t))
    picks = scene.due(jittered, 5.0, None)
    assert len(picks) == 15 and set(np.diff(picks)) <= {3, 4, 5}


def guided_job(seconds: float, batch: int = 5):
    """A simulated live job: the guide fed 0.25 s batches until its sigmas reach the
    target; yields (guide, state) after each batch."""
    guide = PoseGuide(START, "offsets", capacity=400)
    sim = SimulatedShoulder(TRUTH, seed=3)
    for _ in range(int(seconds * 20 / batch)):
        s = sim.take(batch)
        guide.add(s.counts)
        state = guide.state()
        yield guide, state, s
        if state.done:
            return


def test_the_ghost_stands_in_the_cell_the_terminal_names_over_a_whole_job(validator):
    spec = JobSpec(job="test", start=START, params="offsets")
    advised, n, done = set(), 0, False
    for guide, state, s in guided_job(300):
        view = scene.guide_view(guide, state, START)
        words = progress_record(spec, state, 0.0, "running").next_move
        assert view.words == words
        if state.done:
            done = True
            assert view.cell is None and view.target is None and words == ""
            msg = check(scene.guide_target_update(START, view, None, T_NS), validator)
            assert not msg["entities"] and {d["id"] for d in msg["deletions"]} == {"ghost",
                                                                                   "arrow"}
            break
        region = state.next_move
        assert region is not None and view.cell == region.cell
        assert guide.region(region.cell).words == words
        # the ghost's pose, classified as the guide classifies samples, is in that cell
        assert int(cell_of(view.target[None])[0]) == region.cell
        assert sum(p.advised for p in view.patches) == 1
        advised.add(region.cell)
        if n % 20 == 0:                        # the messages, every 5 s of the job
            q = kinematics.to_quaternion(s.R_true[-1:])[0].tolist()
            msg = check(scene.guide_target_update(START, view, q, T_NS), validator)
            ghost = entity(msg, "ghost")
            assert ghost["metadata"] == [{"key": "cell", "value": str(region.cell)}]
            assert ghost["texts"][0]["text"] == f"next: {words}"
            ori = ghost["cylinders"][0]["pose"]["orientation"]
            R = kinematics.from_quaternion(np.array([[ori[k] for k in "xyzw"]]))
            assert int(cell_of(R)[0]) == region.cell
            # the arrow: from the tip of the plate's axis now to the ghost's
            (arrow,) = entity(msg, "arrow")["arrows"]
            start = np.array([arrow["pose"]["position"][k] for k in "xyz"])
            ori = arrow["pose"]["orientation"]
            along = kinematics.from_quaternion(np.array([[ori[k] for k in "xyzw"]]))[0][:, 0]
            end = start + along * (arrow["shaft_length"] + arrow["head_length"])
            r = np.linalg.norm(start)
            assert np.allclose(start / r, s.R_true[-1][:, 2], atol=1e-5)
            assert np.allclose(end / r, view.target[:, 2], atol=1e-4)
            check(scene.guide_map_update(START, view, T_NS), validator)
        n += 1
    assert done, "the simulated job did not reach its target"
    assert len(advised) > 1                    # the advice moved around the workspace


def test_the_guide_map_shows_coverage_and_the_kept_poses(validator):
    for guide, state, _ in guided_job(30):
        pass
    view = scene.guide_view(guide, state, START)
    msg = check(scene.guide_map_update(START, view, T_NS), validator)
    cells, kept = entity(msg, "cells"), entity(msg, "kept")
    assert len(cells["triangles"]) == len(view.patches)
    reach, cov = guide.cell_coverage()
    assert np.isclose(np.mean(cov == 1.0), state.coverage)
    assert any(p.coverage == 1.0 for p in view.patches) and any(p.coverage < 1 for p in
                                                                 view.patches)
    # colour from red (unvisited) to green (covered)
    greens = [t["color"]["g"] for t in cells["triangles"]]
    order = np.argsort([p.coverage for p in view.patches])
    assert np.all(np.diff(np.array(greens)[order]) >= 0)
    # the kept poses at the tips of their axes, every point on the hemisphere
    assert len(kept["spheres"]) == state.kept == len(view.kept_axes)
    tips = np.array([[s["pose"]["position"][k] for k in "xyz"] for s in kept["spheres"]])
    r = np.linalg.norm(tips, axis=1)
    assert np.allclose(r, r[0], atol=1e-4) and np.all(tips[:, 2] > 0)     # to 0.1 mm
    kept_R = kinematics.forward_kinematics(
        START.geometry(), lengths_from_counts(guide.kept_counts, START),
        weights=1 / START.noise_mm).R
    assert np.allclose(tips / r[:, None], kept_R[:, :, 2], atol=1e-3)


def test_the_job_s_end_deletes_the_guide(validator):
    msg = check(scene.guide_clear(T_NS), validator)
    assert msg["entities"] == []
    assert msg["deletions"] == [{"timestamp": {"sec": T_NS // 10**9, "nsec": T_NS % 10**9},
                                 "type": 1, "id": ""}]


def test_a_session_with_both_scenes_is_a_clean_mcap_foxglove_reads(tmp_path, monkeypatch,
                                                                   validator):
    # the recorder registers on-demand channels from daq.schemas.TOPICS; the wiring will
    # add these two there: here they are added for this test only
    from daq.schemas import TOPICS
    from daq.session import SessionWriter
    from support import doctor
    from support import CTX, samples
    for ch in (scene.SCENE_CHANNEL, scene.GUIDE_CHANNEL):
        monkeypatch.setitem(TOPICS, ch.topic, ch)
    sim = SimulatedShoulder(TRUTH, seed=2).take(60)
    cal = ActiveCalibration(START, 1, "{}", "test")
    derived, _ = derive(cal, sim.counts)
    w = SessionWriter(tmp_path, "scenes", CTX)
    w.open()
    ts = [s.t_wall_ns for s in samples(60)]
    w.write_message(scene.SCENE_TOPIC, ts[0], scene.shoulder_update(START, ts[0], 1))
    job = guided_job(3)
    for k in scene.due(ts, scene.RECORDED_LEGS_HZ, None):
        v, t = derived[k], ts[k]
        w.write_message(scene.SCENE_TOPIC, t, scene.legs_update(START, v.quaternion,
                                                                v.lengths_mm, v.residual_mm, t))
        guide, state, _ = next(job)
        view = scene.guide_view(guide, state, START)
        w.write_message(scene.GUIDE_TOPIC, t, scene.guide_target_update(START, view,
                                                                        v.quaternion, t))
        w.write_message(scene.GUIDE_TOPIC, t, scene.guide_map_update(START, view, t))
    w.write_message(scene.GUIDE_TOPIC, ts[-1], scene.guide_clear(ts[-1]))
    for s, v in zip(samples(60), derived):
        w.write_sample(s, v)
    info = w.close()
    path = tmp_path / info.files[0]
    doctor(path)
    js = node_summary(path)
    for topic in (scene.SCENE_TOPIC, scene.GUIDE_TOPIC):
        assert js["channels"][topic] == {"messageEncoding": "json",
                                         "schemaName": "foxglove.SceneUpdate",
                                         "schemaEncoding": "jsonschema"}
    assert js["counts"][scene.SCENE_TOPIC] == 1 + 3 and js["counts"][scene.GUIDE_TOPIC] == 7
    for topic in (scene.SCENE_TOPIC, scene.GUIDE_TOPIC):
        for _, m in messages(path)[topic]:
            check(m, validator)
