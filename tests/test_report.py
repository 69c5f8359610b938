"""A report an engineer trusts (issue 18): every residual is drawn and tabled against the
level the model predicts for it, and on an accepted simulated fit it sits there within
sampling error; every axis names its quantity and unit; one panel per parameter; the
replaced LVDT stands out before the fit."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from calib import recalibrate
from calib.reduced import reduced_terms
from calib.model import OFFSETS, Parameterization
from calib.reportdata import build_report, residuals
from calib.sensors import counts_to_volts
from calib.simulate import simulate

pytest.importorskip("matplotlib")

TRUTH = {"d03": 100.7}                      # LVDT 3 replaced: its offset 3.7 mm off


def _within(measured: float, expected: float, sd: float, k: float = 4.0) -> bool:
    return abs(measured - expected) <= k * sd


def test_leverage_is_the_hat_matrix_and_the_residuals_sit_at_its_level(model):
    """``1 - h_ii`` is the squared unit null vector of the weighted Jacobian (calib.reduced's
    own, from its minors); the legs' RMS, overall and per LVDT, and the closure RMS
    match what the noise predicts within 4 sigma of sampling."""
    s = simulate(model, 90.0, seed=61)
    r = residuals(s.counts, model)
    ok = r.converged
    n = int(ok.sum())
    assert n > 0.99 * len(s.counts)
    assert np.allclose(r.leverage[ok].sum(axis=1), 3.0)            # trace of a rank-3 H
    param = Parameterization.build(model, OFFSETS)
    t = reduced_terms(model, param, param.x0, counts_to_volts(s.counts, model))
    assert np.allclose(1.0 - r.leverage[ok], t.nvec[ok] ** 2, atol=1e-6)
    assert r.expected_sigma == pytest.approx(0.5)                  # (4 - 3) / 4 left
    assert _within(r.rms_sigma, r.expected_sigma, r.sampling_sigma)
    assert r.sampling_sigma == pytest.approx(1 / math.sqrt(8 * n))
    assert _within(r.closure_rms, 1.0, 1 / math.sqrt(2 * n))
    sd = r.sampling_rms_mm
    assert np.all(sd >= r.expected_rms_mm / np.sqrt(2 * n) - 1e-12)   # h varies: wider
    assert np.all(np.abs(r.rms_mm - r.expected_rms_mm) <= 4 * sd), (r.rms_mm,
                                                                   r.expected_rms_mm, sd)
    assert np.all(r.expected_rms_mm < 0.6 * model.noise_mm)       # about half the noise


@pytest.fixture(scope="module")
def replaced_fit(model):
    """LVDT 3 replaced (offset 3.7 mm off the blueprint): recalibrate --replaced 3 with
    its bench gain, from the blueprint; the report's numbers of the accepted fit."""
    s = simulate(model, 90.0, seed=62, truth=TRUTH)
    decision = recalibrate(s.counts, model, "offsets", replaced=3,
                           gains={"S3": model.values["S3"]})
    assert decision.accepted, decision.refusal
    result = decision.result
    after = model.with_values(decision.parameters)
    return build_report(s.counts, s.t_s, model, after, result.names,
                        used_rows=decision.rows_used, std_after=dict(decision.std),
                        covariance=decision.covariance, replaced_lvdt=3)


def test_an_accepted_fit_sits_at_the_levels_its_reference_lines_say(replaced_fit):
    d = replaced_fit
    h = d.held_out
    assert h is not None and not h.message
    assert _within(h.in_sample_sigma, h.in_sample_expected, h.in_sample_sampling)
    assert _within(h.held_out_sigma, h.held_out_expected, h.held_out_sampling)
    assert 0.45 < h.held_out_expected < 0.55                      # not the A/D noise, 1
    after = d.after
    assert _within(after.rms_sigma, after.expected_sigma, after.sampling_sigma)
    n = int(after.converged.sum())
    assert _within(after.closure_rms, 1.0, 1 / math.sqrt(2 * n))
    assert np.all(np.abs(after.rms_mm - after.expected_rms_mm) <= 4 * after.sampling_rms_mm)
    # before the fit the disagreement is far above the noise, and only LVDT 3's
    # offset explains it down to the noise
    ex = d.explanations
    assert ex.closure_rms > 5
    assert int(np.argmin(ex.closure_rms_left)) == 2 and ex.closure_rms_left[2] < 1.2
    assert np.all(np.delete(ex.closure_rms_left, 2) > 2)
    assert abs(ex.delta_mm[2] - 3.7) < 0.1


def _label_unit(text: str) -> bool:
    return bool(re.search(r"\[[^\]]+\]", text))


def _categorical(axis) -> bool:
    labels = [t.get_text() for t in axis.get_ticklabels() if t.get_text()]
    for text in labels:
        try:
            float(text.replace("\u2212", "-"))
            return False
        except ValueError:
            pass
    return bool(labels)


def test_every_figure_draws_its_reference_and_every_axis_its_unit(replaced_fit, tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from daq.cli.plots import FIGURES, draw_figures, write_report
    d = replaced_fit
    figs = draw_figures(plt, d, "model", "v1")
    try:
        assert list(figs) == list(FIGURES)
        for name, fig in figs.items():
            fig.canvas.draw()                        # tick labels are made when drawn
            for ax in fig.axes:
                if not ax.get_visible():
                    continue
                for axis, label in ((ax.xaxis, ax.get_xlabel()), (ax.yaxis, ax.get_ylabel())):
                    if not any(t.get_text() for t in axis.get_ticklabels()):
                        continue                     # an axis that shows nothing
                    group = (ax.get_shared_x_axes() if axis is ax.xaxis
                             else ax.get_shared_y_axes()).get_siblings(ax)
                    labelled = any(_label_unit(o.get_xlabel() if axis is ax.xaxis
                                               else o.get_ylabel()) for o in group)
                    assert labelled or _categorical(axis), (   # names need no unit
                        name, ax.get_title(), label)
        # heldout.png: the dashed reference over each bar is the predicted level
        ax = figs["heldout.png"].axes[0]
        levels = sorted(float(seg[0][1]) for c in ax.collections
                        if hasattr(c, "get_segments") for seg in c.get_segments())
        h = d.held_out
        assert levels == pytest.approx(sorted([h.in_sample_expected, h.held_out_expected]))
        heights = [p.get_height() for p in ax.patches[:2]]
        assert heights == pytest.approx([h.in_sample_sigma, h.held_out_sigma])
        # residuals_per_lvdt.png: the after row's dashed lines at +- the predicted RMS
        axes = figs["residuals_per_lvdt.png"].axes
        assert len(axes) == 8
        for i, ax in enumerate(axes[4:]):
            dashed = sorted(float(ln.get_ydata()[0]) for ln in ax.get_lines()
                            if ln.get_linestyle() == "--")
            e = d.after.expected_rms_mm[i]
            assert dashed == pytest.approx([-e, e])
            assert f"RMS {d.after.rms_mm[i]:.3f} mm (noise: {e:.3f})" in ax.get_title()
        # the replaced LVDT stands out: its title and bar in red
        assert "LVDT 3 (replaced)" in axes[2].get_title()
        assert axes[2].title.get_color() == "tab:red" and axes[1].title.get_color() == "black"
        bars = figs["before_fit.png"].axes[0].patches
        colours = [matplotlib.colors.to_hex(b.get_facecolor()) for b in bars]
        assert colours[2] == matplotlib.colors.to_hex("tab:red") and len(set(colours)) == 2
        # one panel per parameter, each on its own scale: the 3.7 mm move of d03 does
        # not flatten d01's few hundredths
        panels = [ax for ax in figs["parameter_changes.png"].axes if ax.get_visible()]
        assert [ax.get_ylabel() for ax in panels] == [f"{n} [mm]" for n in d.names]
        spans = {n: np.ptp(ax.get_ylim()) for n, ax in zip(d.names, panels)}
        assert spans["d03"] > 3.0 and spans["d01"] < 0.3
    finally:
        for fig in figs.values():
            plt.close(fig)
    md = write_report(tmp_path / "r", d, "Calibration v1", [], before_name="model",
                      after_name="v1").read_text()
    assert "| the noise alone |" in md and "3 (replaced)" in md
    assert f"predicts {h.in_sample_expected:.3f} +- {h.in_sample_sampling:.3f}" in md
    assert "closure" in md and "hat matrix" in md
