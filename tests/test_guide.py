"""calib.guide: streaming pose selection keeps a bounded, informative subset; its
predicted 1-sigma is the Cramer-Rao bound of the kept poses; the advice points where
the worst sigma falls fastest; unusable samples are left out."""

from __future__ import annotations

import numpy as np
import pytest

from calib import kinematics
from calib.guide import PoseGuide, cell_of, tilt_direction_swivel
from calib.ml import cramer_rao
from calib.model import default_model
from calib.sensors import volts_from_lengths, volts_to_counts
from calib.simulate import SimulatedShoulder, random_poses, reachable

MODEL = default_model()
TRUTH = MODEL.with_values({"d03": 100.7, "S3": 3.731})
START = MODEL.with_values({"S3": 3.731})


def stream(seconds, seed=1):
    return SimulatedShoulder(TRUTH, seed=seed).take(int(seconds * 20))


def test_memory_is_bounded_and_the_kept_subset_beats_the_first_poses():
    sim = stream(90)
    guide = PoseGuide(START, "offsets", capacity=300)
    for i in range(0, len(sim.counts), 20):
        guide.add(sim.counts[i:i + 20])
    assert guide.state().kept == 300 and guide.usable == len(sim.counts) == guide.seen
    idx = guide.kept_index
    assert np.all(np.diff(idx) > 0) and idx[-1] > 300           # later poses got in
    assert np.array_equal(guide.kept_counts, sim.counts[idx])
    first = PoseGuide(START, "offsets", capacity=300)
    first.add(sim.counts[:300])
    rng = np.random.default_rng(0)
    rand = PoseGuide(START, "offsets", capacity=300)
    rand.add(sim.counts[np.sort(rng.choice(len(sim.counts), 300, replace=False))])
    worst = max(guide.sigma())
    assert worst < 0.8 * max(first.sigma()) and worst < max(rand.sigma())


def test_predicted_sigma_is_the_cramer_rao_bound_of_the_kept_poses():
    sim = stream(40, seed=4)
    guide = PoseGuide(START, "offsets", capacity=400)
    for i in range(0, len(sim.counts), 20):
        guide.add(sim.counts[i:i + 20])
    crb = np.sqrt(np.diag(cramer_rao(TRUTH, sim.R_true[guide.kept_index], "offsets")))
    # linearised at the start (d03 3.7 mm off), on noisy poses: within 8 %; at the
    # truth (where the final fit ends), within 2 %
    assert np.allclose(guide.sigma(), crb, rtol=0.08)
    guide.relinearize(TRUTH)
    assert np.allclose(guide.sigma(), crb, rtol=0.02)


def test_flagged_clipped_and_unsolvable_samples_are_not_poses():
    sim = stream(5)
    counts = sim.counts.copy()
    status = np.zeros(len(counts), dtype=int)
    status[:10] = 4                              # channel 3 flagged
    counts[10:20, 1] = 4095                      # clipped
    counts[20:25, 0] = 0
    guide = PoseGuide(START, "offsets")
    assert guide.add(counts, status) == len(counts) - 25
    assert guide.seen == len(counts) and guide.state().kept == len(counts) - 25
    assert guide.kept_index.min() == 25


def test_the_advice_points_where_the_worst_sigma_falls_fastest():
    rng = np.random.default_rng(3)
    R = random_poses(TRUTH, 4000, rng)
    tilt, _, swivel = tilt_direction_swivel(R)
    near = R[(tilt < 15) & (np.abs(swivel) < 30)][:300]        # an operator who barely moves

    def counts_of(R):
        d = kinematics.inverse_kinematics(TRUTH.geometry(), R)
        v = volts_from_lengths(d, TRUTH) + rng.normal(0, TRUTH.noise_V_rms, d.shape)
        return volts_to_counts(v, TRUTH)

    guide = PoseGuide(START, "offsets")
    guide.add(counts_of(near))
    state = guide.state()
    assert not state.done and state.coverage < 0.2
    region = state.next_move
    assert region is not None and region.tilt_deg[0] >= 15 or abs(region.swivel_deg[0]) >= 30
    assert "tilt" in region.words or "swivel" in region.words

    def worst_after(mask):
        g = PoseGuide(START, "offsets")
        g.add(counts_of(near))
        g.add(counts_of(R[mask][:40]))
        return max(g.sigma())

    t, d, s = tilt_direction_swivel(R)
    lo, hi = region.tilt_deg
    inside = (t >= lo) & (t < hi) & (s >= region.swivel_deg[0]) & (s < region.swivel_deg[1])
    if region.direction_deg is not None:
        a, b = region.direction_deg
        inside &= ((d - a) % 360.0) < ((b - a) % 360.0)
    assert inside.sum() >= 40
    assert worst_after(inside) < worst_after((tilt < 15) & (np.abs(swivel) < 30))


def test_done_when_every_sigma_reaches_its_target_and_gain_targets_scale():
    guide = PoseGuide(START, "offsets,S3", target_mm=0.05)
    assert guide.targets[-1] == pytest.approx(0.05 / 10.0) and guide.units[-1] == "mm/V"
    assert guide.state().sigma == (None,) * 5 and not guide.state().done
    with pytest.raises(ValueError, match="target_mm"):
        PoseGuide(START, "offsets", target_mm=0)


@pytest.mark.parametrize("noise_corr", [0.0, 0.8])
def test_after_a_decision_the_prediction_is_the_decided_sigma(noise_corr):
    # noise correlated in time: the decision's 1-sigma is well above the bound, and the
    # guide must not go on predicting the bound (the job would stop on it and refit)
    from calib.decision import recalibrate
    sim = SimulatedShoulder(TRUTH, seed=6, noise_corr=noise_corr).take(800)
    guide = PoseGuide(START, "offsets")
    for i in range(0, len(sim.counts), 5):
        guide.add(sim.counts[i:i + 5])
    d = recalibrate(guide.kept_counts, MODEL, "offsets", gains={"S3": 3.731}, replaced=3)
    assert d.accepted, d.refusal
    scale = d.sigma_over_bound
    guide.relinearize(START.with_values({n: d.parameters[n] for n in d.identified}), scale)
    want = np.array([d.std[n] for n in guide.names])
    assert np.allclose(guide.sigma(), want, rtol=0.01)
    if noise_corr:
        assert min(scale.values()) > 1.8
    else:
        assert scale == pytest.approx(dict.fromkeys(guide.names, 1.0))
    guide.relinearize(TRUTH)                       # no new decision: the scale stays
    assert np.allclose(guide.sigma(), want, rtol=0.03)


def test_the_predicted_sigma_stays_the_bound_of_the_kept_rows_while_the_guide_fills():
    # offsets and geometry from the blueprint, the daemon's batches of 5: the first
    # identifiable inverse is nearly singular; rank-one updates from it cancelled until
    # a variance came out 0 (a premature "done": live jobs decided on 200-300 poses)
    counts = SimulatedShoulder(MODEL.with_values({"d03": 100.7, "S3": 3.731}),
                               seed=5).take(600).counts
    guide = PoseGuide(MODEL, "offsets,geometry", capacity=1200)
    checked = 0
    for i in range(0, len(counts), 5):
        guide.add(counts[i:i + 5])
        sigma = guide.sigma()
        if sigma is None:
            continue
        G = guide._rows[:guide._kept]
        exact = np.sqrt(np.diag(np.linalg.inv(G.T @ G)))
        assert np.allclose(sigma, exact, rtol=1e-4), i
        checked += 1
    assert checked > 100


def test_every_cell_s_words_bands_and_target_pose_name_the_same_cell():
    # what a drawing of the advice shows (daq.scene's ghost) and the words the terminal
    # prints come from one Region: its target pose falls in its own cell, inside its bands
    guide = PoseGuide(START, "offsets")
    cells, covered = guide.cell_coverage()
    assert np.array_equal(cells, guide.reachable_cells) and np.all(covered == 0)
    for c in cells.tolist():
        region = guide.region(c)
        R = guide.target_pose(region)
        assert region.cell == c and int(cell_of(R[None])[0]) == c
        tilt, direction, swivel = (float(v[0]) for v in tilt_direction_swivel(R[None]))
        assert region.tilt_deg[0] <= tilt < region.tilt_deg[1]
        assert region.swivel_deg[0] <= swivel < region.swivel_deg[1]
        if region.direction_deg is not None:
            a, b = region.direction_deg
            assert (direction - a) % 360.0 < (b - a) % 360.0
        assert reachable(START, R[None]).all()                # the legs' stroke allows it
    sim = stream(10)
    guide.add(sim.counts)
    cells, covered = guide.cell_coverage()
    assert np.isclose(np.mean(covered == 1.0), guide.state().coverage) and covered.max() == 1.0
