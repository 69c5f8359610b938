"""A calibration report on disk: PNG plots and a short Markdown summary.

``daqctl calib report N --out DIR`` and ``daqctl recalibrate ... --report DIR`` (also
for a refused fit, so the technician sees why) write into ``DIR``:

- ``residuals_per_lvdt.png``: each LVDT's residuals before (the parent) and after;
- ``residuals_over_time.png``: the four legs' residuals along the session, both;
- ``poses.png``: the poses over the tilt/swivel workspace, the fitted ones marked;
- ``parameter_changes.png``: identified parameters against the parent, error bars
  of the combined 1-sigma;
- ``correlation.png``: the identified set's correlation matrix;
- ``heldout.png``: the 80 %/20 % check;
- ``report.md``: the provenance, the numbers, and the pictures.

The numbers come from :mod:`calib.report`; matplotlib (the ``[report]`` extra) is
imported only here, with the Agg backend (no display needed), and only when a
report is asked for.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .errors import DaqError

if TYPE_CHECKING:
    from calib.decision import Decision
    from calib.model import ShoulderModel
    from calib.report import ReportData
    from calib.store import CalibrationRecord

    from .rawfile import RawSamples

__all__ = ["ReportError", "report_version", "report_decision", "write_report", "FIGURES"]

#: The PNG files a report writes, in the order the summary shows them.
FIGURES = ("residuals_per_lvdt.png", "residuals_over_time.png", "poses.png",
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
    from calib.report import build_report
    from calib.store import rows_from_ranges

    from .rawfile import RawFileError, read_parts, read_raw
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
                        loss=fit.get("loss") or "linear")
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
                    before_name: str, after_name: str | None = None) -> Path:
    """The report of a fit ``recalibrate`` just made, accepted (``after_name``: the
    version written) or refused.

    Raises
    ------
    ReportError
    """
    from calib.report import build_report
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
                        std_after=dict(decision.std) if after is not None else None,
                        covariance=cov, method=result.method if result else "ml",
                        loss=str(decision.fit.get("loss", "linear")) if decision.fit
                        else "linear")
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
    for name, draw in zip(FIGURES, (_per_lvdt, _over_time, _poses, _changes, _correlation,
                                    _held_out)):
        fig = plt.figure(figsize=(8, 5), dpi=100)
        try:
            if draw(fig, data, before_name, after_name):
                path = out / name
                try:
                    fig.savefig(path, format="png")
                except OSError as exc:
                    raise ReportError(f"{path}: cannot write: {exc.strerror or exc}") \
                        from None
                drawn.append(name)
        finally:
            plt.close(fig)
    md = out / "report.md"
    try:
        atomic_write(md, _markdown(data, title, head, before_name, after_name, drawn))
    except OSError as exc:
        raise ReportError(f"{md}: cannot write: {exc.strerror or exc}") from None
    return md


# -- the figures (each returns False when it has nothing to show) ----------------------

def _per_lvdt(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    axes = fig.subplots(1, 4, sharey=True)
    for i, ax in enumerate(axes):
        series = [d.before.mm[d.before.converged, i]]
        labels = [before]
        if d.after is not None:
            series.append(d.after.mm[d.after.converged, i])
            labels.append(after)
        ax.boxplot(series, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30)
        ax.set_title(f"LVDT {i + 1}")
        ax.axhline(0.0, color="grey", lw=0.5)
    axes[0].set_ylabel("residual, mm (predicted - measured)")
    fig.suptitle("Leg residuals per LVDT, before and after")
    fig.tight_layout()
    return True


def _over_time(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    rows = [(before, d.before)] + ([(after, d.after)] if d.after is not None else [])
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, res) in zip(axes, rows):
        for i in range(4):
            ax.plot(d.t_s, res.mm[:, i], lw=0.5, label=f"LVDT {i + 1}")
        ax.set_ylabel(f"{name}, mm")
    axes[0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("time, s")
    fig.suptitle("Leg residuals over the session")
    fig.tight_layout()
    return True


def _poses(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    res = d.after if d.after is not None else d.before
    ax = fig.add_subplot(projection="polar")
    alpha = np.radians(res.zyz_deg[:, 0])
    beta = res.zyz_deg[:, 1]
    ax.scatter(alpha[~d.used], beta[~d.used], s=2, color="lightgrey", label="not used")
    ax.scatter(alpha[d.used], beta[d.used], s=2, color="tab:blue", label="used in the fit")
    ax.set_title("Poses: swivel alpha (angle) and tilt beta (radius, degrees)")
    ax.legend(loc="lower left", fontsize=7)
    return True


def _changes(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    if not d.changes:
        return False
    ax = fig.add_subplot()
    x = np.arange(len(d.changes))
    ch = np.array([c.change for c in d.changes])
    err = np.array([c.sigma for c in d.changes])
    ax.errorbar(x, ch, yerr=err, fmt="o", capsize=4, label="change +- combined 1-sigma")
    ax.errorbar(x, ch, yerr=3 * err, fmt="none", capsize=2, alpha=0.4, label="3 sigma")
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_xticks(x, [c.name for c in d.changes])
    ax.set_ylabel(f"{after} - {before}")
    ax.set_title("Parameter changes against the parent")
    ax.legend(fontsize=7)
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
    for i in range(k):
        for j in range(k):
            v = d.correlation[i, j]
            if math.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax)
    ax.set_title(f"Correlation of the identified parameters ({after})")
    fig.tight_layout()
    return True


def _held_out(fig: Any, d: "ReportData", before: str, after: str) -> bool:
    h = d.held_out
    if h is None or not math.isfinite(h.held_out_sigma):
        return False
    ax = fig.add_subplot()
    ax.bar([f"fitted on 80 %\n({h.train} samples)", f"held out 20 %\n({h.test} samples)"],
           [h.in_sample_sigma, h.held_out_sigma], color=["tab:blue", "tab:orange"])
    ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="A/D noise")
    ax.set_ylabel("RMS leg residual, units of the sensor noise")
    ax.set_title(f"Held-out check: ratio {h.ratio:.3f} (near 1: no overfitting)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return True


def _markdown(d: "ReportData", title: str, head: Sequence[str], before: str, after: str,
              drawn: Sequence[str]) -> str:
    out = [f"# {title}", "", *head, "", "## Residuals per LVDT (RMS, mm)", "",
           "| | LVDT 1 | LVDT 2 | LVDT 3 | LVDT 4 | all, sigma |", "|---|---|---|---|---|---|"]
    for name, res in [(before, d.before)] + ([(after, d.after)] if d.after else []):
        out.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in res.rms_mm)
                   + f" | {res.rms_sigma:.3f} |")
    if d.changes:
        out += ["", f"## Parameters ({before} -> {after})", "",
                "| parameter | before | after | change | combined 1-sigma | z |",
                "|---|---|---|---|---|---|"]
        for c in d.changes:
            z = c.change / c.sigma if c.sigma > 0 else math.nan
            out.append(f"| {c.name} | {c.before:.4f} | {c.after:.4f} | {c.change:+.4f} | "
                       f"{c.sigma:.4f} | {z:+.1f} |")
    h = d.held_out
    if h is not None:
        out += ["", "## Held-out check", ""]
        if h.message:
            out.append(h.message)
        else:
            out.append(f"Fitted on {h.train} samples (80 %, time blocks), tested on "
                       f"{h.test}: RMS residual {h.in_sample_sigma:.3f} sigma in the fit, "
                       f"{h.held_out_sigma:.3f} sigma held out (ratio {h.ratio:.3f}; near "
                       "1 means the calibration is not fitting noise).")
    out += [f"- {n}" for n in d.notes]
    out += ["", "## Plots", ""] + [f"![{n[:-4]}]({n})" for n in drawn]
    return "\n".join(out) + "\n"
