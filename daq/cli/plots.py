"""A calibration report on disk: PNG plots and a short Markdown summary.

``daqctl calib report N --out DIR`` and ``daqctl recalibrate ... --report DIR`` (also
for a refused fit, so the technician sees why) write into ``DIR``:

- ``residuals_per_lvdt.png``: each LVDT's residuals before (the parent) and after,
  against the RMS the A/D noise alone gives (:class:`calib.reportdata.Residuals`);
- ``before_fit.png``: which LVDT's offset alone explains the disagreement before the
  fit (a replaced LVDT, marked in red everywhere, stands out);
- ``residuals_over_time.png``: the four legs' residuals along the session, both;
- ``poses.png``: the poses over the tilt/swivel workspace, the fitted ones marked;
- ``parameter_changes.png``: one panel per identified parameter, before and after
  with their 1-sigma, each on its own scale;
- ``correlation.png``: the identified set's correlation matrix;
- ``heldout.png``: the 80 %/20 % check against the levels the noise predicts;
- ``report.md``: the provenance, the numbers, what each means and what it is compared
  against, and the pictures.

The numbers come from :mod:`calib.reportdata`; matplotlib (the ``[report]`` extra) is
imported only here, with the Agg backend (no display needed), and only when a
report is asked for.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from ..errors import DaqError

if TYPE_CHECKING:
    from calib.decision import Decision
    from calib.model import ShoulderModel
    from calib.reportdata import ReportData
    from calib.store import CalibrationRecord

    from ..rawfile import RawSamples

__all__ = ["ReportError", "report_version", "report_decision", "write_report", "draw_figures",
           "FIGURES"]

#: The PNG files a report writes, in the order the summary shows them.
FIGURES = ("residuals_per_lvdt.png", "before_fit.png", "residuals_over_time.png", "poses.png",
           "parameter_changes.png", "correlation.png", "heldout.png")


class ReportError(DaqError):
    """A report that cannot be made (no matplotlib, data changed, unwritable DIR)."""


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise ReportError("reports need matplotlib: pip install 'shoulder-daq[report]'") \
            from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def report_version(rec: "CalibrationRecord", parent: "CalibrationRecord | None",
                   base: "ShoulderModel", out: Path) -> Path:
    """The report of a stored version, from the data files it records (their SHA-256
    checked: a file changed since the fit is refused by name).

    Raises
    ------
    ReportError
    """
    from calib.files import sha256_file
    from calib.model import ModelError
    from calib.reportdata import build_report
    from calib.store import rows_from_ranges

    from ..rawfile import RawFileError, read_parts, read_raw
    files = [str(f.get("file")) for f in rec.data_files]
    if not files:
        raise ReportError(f"v{rec.version}: records no data file to report on")
    for f in rec.data_files:
        try:
            digest = sha256_file(str(f.get("file")))
        except OSError as exc:
            raise ReportError(f"{f.get('file')}: cannot read the data of v{rec.version}: "
                              f"{exc.strerror or exc}") from None
        if digest != f.get("sha256"):
            raise ReportError(f"{f.get('file')}: changed since v{rec.version} was fitted "
                              "(its sha256 differs): refused")
    try:
        raw = read_raw(files[0]) if len(files) == 1 else read_parts([Path(f) for f in files])
        before = parent.to_model(base) if parent else base
        after = rec.to_model(base)
    except (RawFileError, ModelError) as exc:
        raise ReportError(str(exc)) from None
    used = rows_from_ranges(rec.samples_used["rows"]) if rec.samples_used else None
    fit = rec.fit or {}
    data = build_report(raw.counts, raw.t_s, before, after, rec.identified, used_rows=used,
                        std_after=rec.std, std_before=parent.std if parent else None,
                        covariance=rec.covariance, method=fit.get("method") or "ml",
                        loss=fit.get("loss") or "linear", replaced_lvdt=rec.replaced_lvdt)
    title = f"Calibration v{rec.version}"
    head = [f"- created {rec.created} by {rec.user or '?'} on {rec.host or '?'} "
            f"({rec.software_version or '?'})",
            f"- parent: {'v' + str(rec.previous) if rec.previous else 'none (the model)'}",
            f"- data: {', '.join(files)}" + (f" (session {rec.session_id})"
                                            if rec.session_id else ""),
            f"- method {fit.get('method')}, loss {fit.get('loss', 'linear')}, "
            f"{(rec.samples_used or {}).get('count', len(raw))} samples used, residual RMS "
            f"{_num(fit.get('residual_rms_mm'))} mm, condition {_num(fit.get('condition'))}"]
    if rec.replaced_lvdt:
        head.append(f"- replaced LVDT: {rec.replaced_lvdt}")
    if rec.forced_gates:
        head.append(f"- gates overridden with --force: {', '.join(rec.forced_gates)}")
    head += [f"- note: {n}" for n in rec.notes]
    before_name = f"v{rec.previous}" if parent else "model"
    return write_report(out, data, title, head, before_name=before_name,
                        after_name=f"v{rec.version}")


def report_decision(decision: "Decision", raw: "RawSamples", out: Path,
                    before_name: str, after_name: str | None = None,
                    replaced_lvdt: int | None = None) -> Path:
    """The report of a fit ``recalibrate`` just made, accepted (``after_name``: the
    version written) or refused; ``replaced_lvdt`` as given with ``--replaced``.

    Raises
    ------
    ReportError
    """
    from calib.reportdata import build_report
    result = decision.result
    after = result.model if result is not None and result.success else None
    names = tuple(result.names) if result is not None else ()
    rows = None
    if result is not None:
        poses = result.diagnostics.poses
        if poses is not None and poses.indices is not None:
            rows = list(poses.indices)
        else:
            rows = np.flatnonzero(decision.quality.usable).tolist()
    cov = result.cov if result is not None and after is not None else None
    data = build_report(raw.counts, raw.t_s, decision.start, after, names, used_rows=rows,
                        std_after=(dict(decision.std) or dict(result.std_by_name)
                                   if result is not None and after is not None else None),
                        covariance=cov, method=result.method if result else "ml",
                        loss=str(decision.fit.get("loss", "linear")) if decision.fit
                        else "linear", replaced_lvdt=replaced_lvdt)
    refused = decision.refusal
    title = ("Refused recalibration" if refused else "Recalibration") + f" from {raw.source}"
    head = [f"- data: {raw.source} ({len(raw)} samples, "
            f"{decision.quality.samples} usable)"]
    if refused is not None:
        head.insert(0, f"- **refused** (gate `{refused.gate}`): {refused.message}")
    head += [f"- note: {n}" for n in decision.notes]
    return write_report(out, data, title, head, before_name=before_name,
                        after_name=after_name or ("refused fit" if refused else "new fit"))


def _num(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) else "?"


def write_report(out: Path, data: "ReportData", title: str, head: Sequence[str], *,
                 before_name: str, after_name: str) -> Path:
    """Draw :data:`FIGURES` and write ``report.md`` into ``out``; returns its path.

    Raises
    ------
    ReportError
        No matplotlib, or ``out`` cannot be written.
    """
    from calib.files import atomic_write
    plt = _pyplot()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out}: cannot create: {exc.strerror or exc}") from None
    drawn = []
    figures = draw_figures(plt, data, before_name, after_name)
    try:
        for name, fig in figures.items():
            path = out / name
            try:
                fig.savefig(path, format="png")
            except OSError as exc:
                raise ReportError(f"{path}: cannot write: {exc.strerror or exc}") from None
            drawn.append(name)
    finally:
        for fig in figures.values():
            plt.close(fig)
    md = out / "report.md"
    try:
        atomic_write(md, _markdown(data, title, head, before_name, after_name, drawn))
    except OSError as exc:
        raise ReportError(f"{md}: cannot write: {exc.strerror or exc}") from None
    return md


def draw_figures(plt: Any, data: "ReportData", before_name: str, after_name: str
                 ) -> dict[str, Any]:
    """The report's matplotlib figures by file name (those with something to show), in
    :data:`FIGURES` order; the caller saves and closes them."""
    out: dict[str, Any] = {}
    for name, draw in zip(FIGURES, (_per_lvdt, _before_fit, _over_time, _poses, _changes,
                                    _correlation, _held_out)):
        fig = plt.figure(figsize=(10, 6.5), dpi=100)
        if draw(fig, data, before_name, after_name):
            out[name] = fig
        else:
            plt.close(fig)
    return out


# -- the figures (each returns False when it has nothing to show) ----------------------

#: The colour that marks the replaced LVDT, and the legs' own (none of them red).
_REPLACED = "tab:red"
_LEG_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def _unit(name: str) -> str:
    return "mm/V" if name[:1] == "S" else "mm"


def _lvdt_title(ax: Any, i: int, d: "ReportData", extra: str = "") -> None:
    replaced = d.replaced_lvdt == i + 1
    ax.set_title(f"LVDT {i + 1}" + (" (replaced)" if replaced else "") + extra, fontsize=9,
                 color=_REPLACED if replaced else "black",
                 fontweight="bold" if replaced else "normal")
    if replaced:
        for side in ax.spines.values():
            side.set_color(_REPLACED)
            side.set_linewidth(2.0)


def _per_lvdt(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    rows = [(before, d.before)] + ([(after, d.after)] if d.after is not None else [])
    axes = fig.subplots(len(rows), 4, sharey="row", squeeze=False)
    for r, (name, res) in enumerate(rows):
        rms, expected = res.rms_mm, res.expected_rms_mm
        for i, ax in enumerate(axes[r]):
            ax.boxplot([res.mm[res.converged, i]], showfliers=False, widths=0.5)
            ax.set_xticks([1], [name])
            for sign in (1, -1):
                ax.axhline(sign * expected[i], color="tab:green", ls="--", lw=1,
                           label="+-RMS the noise predicts" if sign > 0 else None)
            ax.axhline(0.0, color="grey", lw=0.5)
            _lvdt_title(ax, i, d, f"\nRMS {rms[i]:.3f} mm (noise: {expected[i]:.3f})")
        axes[r][0].set_ylabel(f"{name}: residual [mm]\n(predicted - measured)")
    axes[0][0].legend(loc="lower left", fontsize=7)
    fig.suptitle("Leg residuals per LVDT (box: quartiles, whiskers 1.5 IQR) against the "
                 "RMS the A/D noise alone gives")
    fig.tight_layout()
    return True


def _before_fit(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    ex = d.explanations
    if not np.all(np.isfinite(ex.closure_rms_left)):
        return False
    left, right = fig.subplots(1, 2)
    x = np.arange(1, 5)
    colours = [_REPLACED if d.replaced_lvdt == i else "tab:blue" for i in x]
    left.bar(x, ex.closure_rms_left, color=colours)
    left.axhline(ex.closure_rms, color="tab:orange", ls="-", lw=1,
                 label=f"with no move: {ex.closure_rms:.2f}")
    left.axhline(1.0, color="tab:green", ls="--", lw=1, label="the A/D noise alone: 1")
    left.set_xticks(x, [f"LVDT {i}" + ("\n(replaced)" if d.replaced_lvdt == i else "")
                        for i in x])
    left.set_xlabel("the LVDT whose offset alone is moved")
    left.set_ylabel("closure residual RMS left [noise sigma]")
    left.set_title("Disagreement left if this LVDT alone had moved", fontsize=9)
    left.legend(fontsize=7)
    right.errorbar(x, ex.delta_mm, yerr=ex.std_mm, fmt="none", ecolor="black", capsize=4)
    right.scatter(x, ex.delta_mm, c=colours, zorder=3)
    right.axhline(0.0, color="grey", lw=0.5)
    right.set_xticks(x, [f"LVDT {i}" for i in x])
    right.set_xlabel("LVDT")
    right.set_ylabel("offset move that best explains it [mm]")
    right.set_title("Its size (true minus the model's, +- 1-sigma)", fontsize=9)
    fig.suptitle(f"Before the fit ({before}): which LVDT's offset explains the four "
                 "LVDTs' disagreement")
    fig.tight_layout()
    return True


def _over_time(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    rows = [(before, d.before)] + ([(after, d.after)] if d.after is not None else [])
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, res) in zip(axes, rows):
        for i in range(4):
            ax.plot(d.t_s, res.mm[:, i], lw=0.5, label=f"LVDT {i + 1}",
                    color=_REPLACED if d.replaced_lvdt == i + 1 else _LEG_COLOURS[i])
        level = float(np.sqrt(np.mean(res.expected_rms_mm ** 2)))
        for sign in (1, -1):
            ax.axhline(sign * level, color="black", ls="--", lw=1,
                       label=f"+-{level:.3f} mm: RMS the noise predicts" if sign > 0 else None)
        ax.set_ylabel(f"{name}: residual [mm]")
    axes[0].legend(loc="upper right", fontsize=7, ncol=5)
    axes[-1].set_xlabel("time since the start of the session [s]")
    fig.suptitle("Leg residuals (predicted - measured) over the session")
    fig.tight_layout()
    return True


def _poses(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    res = d.after if d.after is not None else d.before
    ax = fig.add_subplot(projection="polar")
    alpha = np.radians(res.zyz_deg[:, 0])
    beta = res.zyz_deg[:, 1]
    ax.scatter(alpha[~d.used], beta[~d.used], s=2, color="lightgrey", label="not used")
    ax.scatter(alpha[d.used], beta[d.used], s=2, color="tab:blue", label="used in the fit")
    ax.set_xlabel("swivel alpha [deg] (angle around)")
    ax.set_ylabel("tilt beta [deg] (distance from the centre)", labelpad=28)
    ax.set_title("Poses over the workspace (Z-Y-Z angles)")
    ax.legend(loc="lower left", fontsize=7, bbox_to_anchor=(-0.35, -0.1))
    fig.tight_layout()
    return True


def _changes(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    if not d.changes:
        return False
    k = len(d.changes)
    cols = min(k, 4)
    axes = fig.subplots((k + cols - 1) // cols, cols, squeeze=False).ravel()
    for ax, c in zip(axes, d.changes):
        ax.errorbar([0, 1], [c.before, c.after], yerr=[c.sigma_before, c.sigma_after],
                    fmt="o", capsize=5, color="tab:blue")
        ax.set_xticks([0, 1], [before, after])
        ax.set_xlim(-0.5, 1.5)
        ax.set_ylabel(f"{c.name} [{_unit(c.name)}]")
        z = f"z = {c.z:+.1f}" if math.isfinite(c.z) else "no 1-sigma"
        big = math.isfinite(c.z) and abs(c.z) > 3
        ax.set_title(f"{c.name}: {c.change:+.4f} {_unit(c.name)}\n+- {c.sigma:.4f} ({z})",
                     fontsize=9, color="tab:red" if big else "black")
        ax.ticklabel_format(axis="y", useOffset=False)
    for ax in axes[k:]:
        ax.set_visible(False)
    fig.suptitle(f"Identified parameters, {before} -> {after} (+- 1-sigma; each its own "
                 "scale; red: more than 3 combined sigma)")
    fig.tight_layout()
    return True


def _correlation(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    if d.correlation is None:
        return False
    ax = fig.add_subplot()
    im = ax.imshow(d.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    k = len(d.names)
    ax.set_xticks(range(k), d.names, rotation=45)
    ax.set_yticks(range(k), d.names)
    ax.set_xlabel("identified parameter")
    ax.set_ylabel("identified parameter")
    for i in range(k):
        for j in range(k):
            v = d.correlation[i, j]
            if math.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if abs(v) > 0.6 else "black")
    bar = fig.colorbar(im, ax=ax)
    bar.set_label("correlation coefficient [-]")
    ax.set_title(f"Correlation of the identified parameters ({after})")
    fig.tight_layout()
    return True


def _held_out(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    h = d.held_out
    if h is None or not math.isfinite(h.held_out_sigma):
        return False
    ax = fig.add_subplot()
    x = np.array([0, 1])
    ax.bar(x, [h.in_sample_sigma, h.held_out_sigma], width=0.5,
           color=["tab:blue", "tab:orange"])
    for xi, level, spread in ((0, h.in_sample_expected, h.in_sample_sampling),
                              (1, h.held_out_expected, h.held_out_sampling)):
        ax.hlines(level, xi - 0.35, xi + 0.35, color="black", ls="--", lw=1.2,
                  label="the noise alone predicts (+- 2 sigma of sampling)" if xi == 0
                  else None)
        ax.fill_between([xi - 0.35, xi + 0.35], level - 2 * spread, level + 2 * spread,
                        color="grey", alpha=0.3, lw=0)
    ax.set_xticks(x, [f"fitted on 80 %\n({h.train} samples): {h.in_sample_sigma:.3f}",
                      f"held out 20 %\n({h.test} samples): {h.held_out_sigma:.3f}"])
    ax.set_xlabel("samples the residual is taken on")
    ax.set_ylabel("RMS leg residual [noise sigma]")
    ax.set_ylim(0, max(1.0, 1.3 * max(h.held_out_sigma, h.in_sample_sigma)))
    ax.set_title(f"Held-out check: ratio {h.ratio:.3f} (the noise alone: "
                 f"{h.held_out_expected / h.in_sample_expected:.3f}); a model that fits "
                 "noise does worse held out", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return True


def _markdown(d: "ReportData", title: str, head: Sequence[str], before: str, after: str,
              drawn: Sequence[str]) -> str:
    out = [f"# {title}", "", *head, "", "## Residuals per LVDT", "",
           "Each leg's residual is its predicted minus its measured length (mm) after "
           "solving the three joint angles from all four legs. That solve absorbs three "
           "of the four legs' noise, so even a perfect calibration leaves each leg an "
           "RMS of sigma_i sqrt(1 - h_ii) (h the hat matrix of the solve, about half the "
           "A/D noise: the row \"the noise alone\"), and in noise units 0.5 over all "
           "legs. The closure residual (the one redundant equation, eq. 4, in noise "
           "units; the summary's `residual RMS` in mm is it times the noise) should have "
           "RMS 1. A calibration is right when its numbers sit at these levels (+- the "
           "1-sigma by which noise alone moves an RMS over this many samples).", "",
           "| RMS | LVDT 1, mm | LVDT 2, mm | LVDT 3, mm | LVDT 4, mm | all legs, noise "
           "sigma | closure, noise sigma |", "|---|---|---|---|---|---|---|"]
    for name, res in [(before, d.before)] + ([(after, d.after)] if d.after else []):
        out.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in res.rms_mm)
                   + f" | {res.rms_sigma:.3f} | {res.closure_rms:.3f} |")
    ref = d.after if d.after is not None else d.before
    out.append("| the noise alone | " + " | ".join(
        f"{v:.4f} +- {sd:.4f}" for v, sd in zip(ref.expected_rms_mm, ref.sampling_rms_mm))
               + f" | {ref.expected_sigma:.3f} +- {ref.sampling_sigma:.3f} | 1 +- "
               f"{2 * ref.sampling_sigma:.3f} |")
    ex = d.explanations
    if np.all(np.isfinite(ex.closure_rms_left)):
        out += ["", f"## Before the fit ({before}): which LVDT explains the disagreement",
                "", "For each LVDT, the offset move that alone best explains the four "
                "legs' disagreement under the model before the fit, and the closure "
                f"residual RMS left with it (now {ex.closure_rms:.3f}; the noise alone "
                "gives 1). A moved or replaced LVDT's move brings it down to about 1; "
                "the others' cannot."
                + (" Here the model already agrees with the data to the noise: nothing "
                   "to explain." if ex.closure_rms < 1.2 else "")
                + (f" LVDT {d.replaced_lvdt} was replaced." if d.replaced_lvdt else ""), "",
                "| LVDT | offset move, mm | 1-sigma, mm | closure RMS left, noise sigma |",
                "|---|---|---|---|"]
        for i in range(4):
            mark = " (replaced)" if d.replaced_lvdt == i + 1 else ""
            out.append(f"| {i + 1}{mark} | {ex.delta_mm[i]:+.4f} | {ex.std_mm[i]:.4f} | "
                       f"{ex.closure_rms_left[i]:.3f} |")
    if d.changes:
        out += ["", f"## Parameters ({before} -> {after})", "",
                "The change of each identified parameter, its combined 1-sigma "
                "(sqrt(sigma_before^2 + sigma_after^2), the two fits taken as "
                "independent; a parameter fixed before counts 0) and z = change / "
                "combined 1-sigma: beyond about 3 it moved for real.", "",
                "| parameter | unit | before | after | change | combined 1-sigma | z |",
                "|---|---|---|---|---|---|---|"]
        for c in d.changes:
            out.append(f"| {c.name} | {_unit(c.name)} | {c.before:.4f} | {c.after:.4f} | "
                       f"{c.change:+.4f} | {c.sigma:.4f} | {c.z:+.1f} |")
    h = d.held_out
    if h is not None:
        out += ["", "## Held-out check", ""]
        if h.message:
            out.append(h.message)
        else:
            out.append(f"The same fit on {h.train} samples (80 %, in time blocks), its "
                       f"RMS leg residual in noise units on them and on the other "
                       f"{h.test}: {h.in_sample_sigma:.3f} fitted (the noise alone "
                       f"predicts {h.in_sample_expected:.3f} +- {h.in_sample_sampling:.3f})"
                       f", {h.held_out_sigma:.3f} held out (predicted "
                       f"{h.held_out_expected:.3f} +- {h.held_out_sampling:.3f}), ratio "
                       f"{h.ratio:.3f} (predicted "
                       f"{h.held_out_expected / h.in_sample_expected:.3f}). Both near "
                       "their predictions: the calibration explains the data down to the "
                       "noise and is not fitting noise (that would show as a held-out "
                       "residual above its prediction).")
    out += [f"- {n}" for n in d.notes]
    out += ["", "## Plots", ""] + [f"![{n[:-4]}]({n})" for n in drawn]
    return "\n".join(out) + "\n"
