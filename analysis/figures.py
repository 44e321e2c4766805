"""The report's figures (matplotlib, Agg backend), one small function per figure.

Each ``fig_*`` function takes analysis results (the ``analyze`` document, `SubjectResult` objects,
a plan document or tables read from the recordings) and returns a `matplotlib.figure.Figure`;
`save` writes it as PNG (and SVG on request) and closes it. Nothing here reads files or imports
``protocol``: the planner's curves (Figs. 8 and 10) come from the ``plan.json`` attachment every
session carries, the force tracking (Fig. 6) from the session's ``/device/state`` channel, and
the model figure (Fig. 7) from ``subjects`` with the nominal model recorded in the session.

Figures after Henderson & Ueda (2014):

- `fig6_tracking`: reference, estimated (eq. 4) and sensor force over one set; tracking error per set.
- `fig7_moment_arm`: rectus femoris knee moment arm vs knee angle at a fixed hip angle.
- `fig8_constant_torque_rf`: predicted RF force under the benchmark's constant knee torques.
- `fig10_actuator_forces`: planned actuator force per set over the exercise range.
- `fig11_binned_emg`: one subject's binned mean ± SD normalised EMG, proposed vs constant torque.
- `fig12_rmsd`: RMS deviation proposed / constant torque at 200 and 550 N, per subject and mean.
- `fig13_set_means`: cohort mean ± SD normalised EMG per set vs f5d, linear fit, stars (p < 0.05).
- `fig_subject_overview`: small multiples, each subject's set means vs f5d.
- `fig_ground_truth`: true RF force vs f5d, and normalised EMG vs true force (simulated cohorts).

`render` builds and saves a report's figures side by side in worker processes (a figure is a
third of a second of drawing, and they are independent of each other).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only; never a display, also in a worker without $DISPLAY

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

__all__ = [
    "save",
    "FigureJob",
    "render",
    "fig6_tracking",
    "fig7_moment_arm",
    "fig8_constant_torque_rf",
    "fig10_actuator_forces",
    "fig11_binned_emg",
    "fig12_rmsd",
    "fig13_set_means",
    "fig_subject_overview",
    "fig_ground_truth",
]

PROPOSED_COLOR = "#1f5fa8"
CONSTANT_COLOR = "#c0392b"
SET_COLORS = ["#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#a6761d", "#666666"]

plt.rcParams.update(
    {
        "figure.dpi": 100,
        "savefig.dpi": 120,
        "font.size": 9,
        "axes.grid": True,
        "grid.alpha": 0.3,
        "axes.spines.top": False,
        "axes.spines.right": False,
        "svg.fonttype": "none",  # text stays text in the SVG (searchable, small)
        "svg.hashsalt": "isotonic",  # stable element ids: the same figure gives the same SVG bytes
    }
)


def save(fig: Figure, path: str | Path, svg: bool = False) -> list[Path]:
    """Write `fig` as ``path`` (PNG) and, with ``svg``, beside it as SVG; close it.

    Returns
    -------
    list of Path
        The files written.
    """
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    out = [path]
    # No timestamp in the PNG: the same data give the same bytes.
    fig.savefig(path, metadata={"Software": None})
    if svg:
        fig.savefig(path.with_suffix(".svg"), metadata={"Date": None, "Creator": None})
        out.append(path.with_suffix(".svg"))
    plt.close(fig)
    return out


@dataclass(frozen=True)
class FigureJob:
    """One figure to make: ``build(*args)`` (a module-level function returning a Figure, or None
    for a figure with nothing to show) saved as ``name`` (PNG, and SVG with ``svg``)."""

    name: str
    build: Callable[..., Figure | None]
    args: tuple = ()
    svg: bool = False


def _render_one(job: FigureJob, out: Path) -> list[str] | None:
    fig = job.build(*job.args)
    return None if fig is None else [p.name for p in save(fig, out / job.name, svg=job.svg)]


def render(jobs: Sequence[FigureJob], out: str | Path, *, workers: int | None = None) -> list[list[str] | None]:
    """Build and save every job's figure into the folder ``out``.

    Parameters
    ----------
    jobs : sequence of FigureJob
    out : str or Path
        Folder of the files.
    workers : int, optional
        Processes drawing side by side (default: the CPU count). They are forked from this one
        where :func:`subjects.workers.start_method` allows it (no pickling of modules, no imports
        to repeat); where it does not, a worker would spend longer starting than drawing, and
        every figure is drawn here, one after the other. The files are the same either way.

    Returns
    -------
    list
        Per job, in order, the names of the files written, or None where ``build`` returned None.
    """
    from concurrent.futures import ProcessPoolExecutor

    from subjects.workers import worker_context

    out = Path(out)
    n = min(len(jobs), workers if workers is not None else (os.cpu_count() or 1))
    ctx = worker_context()
    if n < 2 or ctx.get_start_method() != "fork":
        return [_render_one(job, out) for job in jobs]
    with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
        futures = [pool.submit(_render_one, job, out) for job in jobs]
        return [f.result() for f in futures]


def _knee_axis(ax, lo: float = 45.0, hi: float = 90.0) -> None:
    # The movement runs from flexion (90°) to extension (45°): read it left to right.
    ax.set_xlim(hi + 0.5, lo - 0.5)
    ax.set_xlabel("knee flexion (deg)")


# --------------------------------------------------------------------------------------------
# EMG results


def fig11_binned_emg(subject: Any, proposed_label: str = "set1", constant_label: str = "ct200") -> Figure:
    """Fig. 11 (a)(b): one subject's binned mean ± SD normalised EMG vs knee angle.

    Parameters
    ----------
    subject : analysis.study.SubjectResult
        The subject shown (the report picks a representative one).
    proposed_label, constant_label : str
        The two sets compared (the paper: set 1, f5d = 200 N, and its constant-torque benchmark).

    Returns
    -------
    Figure
        Two panels sharing the y axis; bins without enough data are left as gaps.
    """
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True, layout="constrained")
    for ax, label, title, color in (
        (axes[0], proposed_label, "(a) proposed method", PROPOSED_COLOR),
        (axes[1], constant_label, "(b) constant torque", CONSTANT_COLOR),
    ):
        s = subject.set_by_label(label)
        if s is None:
            ax.text(0.5, 0.5, f"{label} not recorded", transform=ax.transAxes, ha="center")
            ax.set_title(title)
            continue
        c = s.emg
        x = c.edges_deg[:-1] + 0.5 * np.diff(c.edges_deg)
        m = np.where(c.valid, c.mean, np.nan)
        sd = np.where(c.valid, c.sd, np.nan)
        ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.25, lw=0, label="± SD")
        ax.plot(x, m, color=color, lw=1.6, label="mean")
        mm = s.metrics.mean_norm_emg
        if mm is not None:
            ax.axhline(mm, color="k", lw=0.8, ls=":", label=f"mean over range {mm:.3f}")
        rmsd = s.metrics.rmsd_norm_emg
        extra = "" if rmsd is None else f", RMS dev. {rmsd:.4f}"
        ax.set_title(f"{title}: {label}, f5d = {s.segments.f5d_N:g} N\n{s.segments.n_reps} repetitions{extra}", fontsize=9)
        _knee_axis(ax, c.edges_deg[0], c.edges_deg[-1])
        ax.legend(loc="upper left", fontsize=7, frameon=False)
    axes[0].set_ylabel("normalised EMG (fraction of MVC)")
    fig.suptitle(f"{subject.subject}: binned EMG, 0.5° bins over all repetitions", fontsize=10)
    return fig


def fig12_rmsd(doc: Mapping[str, Any]) -> Figure:
    """Fig. 12: RMS deviation, proposed method relative to constant torque, per benchmark level.

    As in the paper the deviations are normalised by the constant-torque value, so the benchmark
    is 1 and a bar below 1 is the fraction of its deviation the proposed method kept. Each
    subject's ratio is a dot, the cohort mean ± SD a bar with error bars.

    Parameters
    ----------
    doc : dict
        The ``analyze`` document (``per_subject[*].benchmark``, ``benchmark``).
    """
    levels = [b["f5d_N"] for b in doc.get("benchmark", [])]
    fig, ax = plt.subplots(figsize=(2.4 + 2.2 * max(1, len(levels)), 3.6), layout="constrained")
    if not levels:
        ax.text(0.5, 0.5, "no constant-torque benchmark sets", transform=ax.transAxes, ha="center")
        return fig
    width = 0.35
    ymax = 1.0
    for i, b in enumerate(doc["benchmark"]):
        ratios = []
        for subj in doc.get("per_subject", []):
            for p in subj.get("benchmark", []):
                if math.isclose(p["f5d_N"], b["f5d_N"]) and p["rmsd_constant"]:
                    ratios.append(p["rmsd_proposed"] / p["rmsd_constant"])
        r = np.asarray(ratios, dtype=float)
        ax.bar(i - width / 2, 1.0, width, color=CONSTANT_COLOR, alpha=0.8, label="constant torque" if i == 0 else None)
        mean = r.mean() if r.size else np.nan
        sd = r.std(ddof=1) if r.size > 1 else 0.0
        ax.bar(i + width / 2, mean, width, yerr=sd, capsize=4, color=PROPOSED_COLOR, alpha=0.8, label="proposed (mean ± SD)" if i == 0 else None)
        jitter = np.linspace(-0.08, 0.08, r.size) if r.size > 1 else np.zeros(r.size)
        ax.scatter(i + width / 2 + jitter, r, s=10, color="k", zorder=3, label="subjects" if i == 0 else None)
        p = (b.get("test") or {}).get("p_one_tailed")
        if p is not None:
            top = max(1.0, float(np.nanmax(r)) if r.size else 1.0, mean + sd if np.isfinite(mean) else 1.0)
            ymax = max(ymax, top)
            ax.text(i, top * 1.05, f"p = {p:.2g}" + (" *" if p < 0.05 else ""), ha="center", fontsize=8)
    ax.set_xticks(range(len(levels)), [f"f5d = {f:g} N\n{b['proposed_set']} vs {b['constant_set']}" for f, b in zip(levels, doc["benchmark"])])
    ax.set_ylabel("RMS deviation / constant-torque value")
    ax.set_title(f"RMS deviation of normalised EMG over the range (N = {doc.get('n_subjects')})", fontsize=9)
    ax.legend(fontsize=7, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3)
    ax.set_ylim(0, 1.2 * ymax)
    return fig


def fig13_set_means(doc: Mapping[str, Any]) -> Figure:
    """Fig. 13: cohort mean ± SD normalised EMG per set vs f5d, the linear fit, adjacent-set stars.

    A star between two adjacent sets marks a one-tailed paired t-test with p < 0.05.

    Parameters
    ----------
    doc : dict
        The ``analyze`` document (``sets``, ``fit``, ``ttests``).
    """
    sets = [s for s in doc.get("sets", []) if s["mean_norm_emg"] is not None]
    fig, ax = plt.subplots(figsize=(5.8, 4.0), layout="constrained")
    if not sets:
        ax.text(0.5, 0.5, "no set means", transform=ax.transAxes, ha="center")
        return fig
    x = np.array([s["f5d_N"] for s in sets])
    y = np.array([s["mean_norm_emg"] for s in sets])
    sd = np.array([s["sd_norm_emg"] if s["sd_norm_emg"] is not None else 0.0 for s in sets])
    ax.bar(x, y, width=50, color=PROPOSED_COLOR, alpha=0.35)
    ax.errorbar(x, y, yerr=sd, fmt="o", color="k", capsize=5, lw=1.2, label="mean ± SD")
    fit = doc.get("fit") or {}
    if fit.get("slope_per_N") is not None:
        xx = np.linspace(x.min() - 30, x.max() + 30, 2)
        ax.plot(xx, fit["intercept"] + fit["slope_per_N"] * xx, color=CONSTANT_COLOR, lw=1.2,
                label=f"linear fit, R² = {fit['r2']:.3f}")
    top = (y + sd).max()
    pos = {s["set"]: (s["f5d_N"], s["mean_norm_emg"] + (s["sd_norm_emg"] or 0.0)) for s in sets}
    for t in doc.get("ttests", []):
        if t["a"] in pos and t["b"] in pos:
            (xa, ya), (xb, yb) = pos[t["a"]], pos[t["b"]]
            h = max(ya, yb) + 0.05 * top
            p = t.get("p_one_tailed")
            mark = "*" if p is not None and p < 0.05 else "n.s."
            ax.plot([xa, xa, xb, xb], [h - 0.015 * top, h, h, h - 0.015 * top], color="k", lw=0.7)
            ax.text(0.5 * (xa + xb), h + 0.01 * top, mark, ha="center", va="bottom", fontsize=11 if mark == "*" else 7)
    ax.set_xticks(x, [f"{s['set']}\n{s['f5d_N']:g} N" for s in sets])
    ax.set_xlabel("desired rectus femoris force f5d")
    ax.set_ylabel("normalised EMG (fraction of MVC)")
    ax.set_ylim(0, top * 1.3)
    ax.set_title(f"Proposed method, N = {doc.get('n_subjects')}; * one-tailed paired t-test p < 0.05", fontsize=9)
    ax.legend(fontsize=8, frameon=False, loc="upper left")
    return fig


def fig_subject_overview(doc: Mapping[str, Any], max_cols: int = 5) -> Figure:
    """Small multiples: each subject's set means vs f5d (proposed) with its benchmark sets.

    Parameters
    ----------
    doc : dict
        The ``analyze`` document (``per_subject``).
    max_cols : int
        Panels per row.
    """
    subs = doc.get("per_subject", [])
    n = max(1, len(subs))
    cols = min(max_cols, n)
    rows = math.ceil(n / cols)
    # Identical panels: fixed margins in inches instead of constrained layout, which measures
    # every panel's text on every draw (a second of a 20-subject report, for the same picture).
    width, height = 2.1 * cols + 0.6, 1.8 * rows + 0.6
    left, right, bottom, top = 0.75, 0.1, 0.5, 0.45  # inches: y label and ticks, x label, title
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), sharex=True, sharey=True, squeeze=False,
                             gridspec_kw=dict(left=left / width, right=1 - right / width, bottom=bottom / height,
                                              top=1 - top / height, wspace=0.12, hspace=0.35))
    for ax in axes.ravel()[len(subs):]:
        ax.set_visible(False)
    for ax, subj in zip(axes.ravel(), subs):
        prop = sorted((s for s in subj["sets"] if s["method"] == "proposed" and s["mean_norm_emg"] is not None), key=lambda s: s["f5d_N"])
        ct = [s for s in subj["sets"] if s["method"] != "proposed" and s["mean_norm_emg"] is not None]
        ax.plot([s["f5d_N"] for s in prop], [s["mean_norm_emg"] for s in prop], "o-", color=PROPOSED_COLOR, ms=3, lw=1)
        ax.plot([s["f5d_N"] for s in ct], [s["mean_norm_emg"] for s in ct], "s", color=CONSTANT_COLOR, ms=4, mfc="none")
        flagged = any(s["issues"] for s in subj["sets"]) or subj["issues"]
        ax.set_title(subj["subject"] + (" (issues)" if flagged else ""), fontsize=8, color="#b35900" if flagged else "k")
        ax.tick_params(labelsize=7)
    fig.supxlabel("f5d (N)", fontsize=8, y=0.12 / height, va="bottom")
    fig.supylabel("normalised EMG (MVC)", fontsize=8, x=0.08 / width, ha="left")
    fig.suptitle("Per subject: set means, proposed (●) and constant torque (□)", fontsize=9, y=1 - 0.08 / height, va="top")
    return fig


def fig_ground_truth(doc: Mapping[str, Any]) -> Figure | None:
    """Simulated cohorts: (a) true RF force vs f5d, (b) normalised EMG vs true RF force.

    Parameters
    ----------
    doc : dict
        The ``analyze`` document (``per_subject[*].sets[*].ground_truth``).

    Returns
    -------
    Figure or None
        None when no session carries ground truth (a hardware cohort).
    """
    pts = [
        (subj["subject"], s) for subj in doc.get("per_subject", []) for s in subj["sets"] if s.get("ground_truth")
    ]
    if not pts:
        return None
    fig, (a, b) = plt.subplots(1, 2, figsize=(9.5, 3.9), layout="constrained")
    prop = [(k, s) for k, s in pts if s["method"] == "proposed"]
    ct = [(k, s) for k, s in pts if s["method"] != "proposed"]
    f = np.array([s["f5d_N"] for _, s in prop])
    rf = np.array([s["ground_truth"]["rf_mean_N"] for _, s in prop])
    a.scatter(f + np.random.default_rng(0).uniform(-8, 8, f.size), rf, s=9, color=PROPOSED_COLOR, alpha=0.6, label="subject, proposed")
    if ct:
        a.scatter([s["f5d_N"] + 15 for _, s in ct], [s["ground_truth"]["rf_mean_N"] for _, s in ct], s=12, marker="s",
                  facecolor="none", color=CONSTANT_COLOR, alpha=0.7, label="subject, constant torque")
    levels = np.unique(f)
    means = [rf[f == lv].mean() for lv in levels]
    sds = [rf[f == lv].std(ddof=1) if (f == lv).sum() > 1 else 0.0 for lv in levels]
    a.errorbar(levels, means, yerr=sds, fmt="D", color="k", capsize=4, ms=5, label="cohort mean ± SD")
    lim = [0.8 * min(levels.min(), rf.min()), 1.1 * max(levels.max(), rf.max())]
    a.plot(lim, lim, color="grey", lw=0.8, ls="--", label="true = desired")
    a.set_xlabel("desired RF force f5d (N)")
    a.set_ylabel("true RF force, mean over range (N)")
    a.set_title("(a) the force the simulated subjects' RF produced", fontsize=9)
    a.legend(fontsize=7, frameon=False)

    subjects = sorted({k for k, _ in pts})
    cmap = plt.get_cmap("tab20")
    for i, k in enumerate(subjects):
        xs = [s["ground_truth"]["rf_mean_N"] for kk, s in pts if kk == k and s["mean_norm_emg"] is not None]
        ys = [s["mean_norm_emg"] for kk, s in pts if kk == k and s["mean_norm_emg"] is not None]
        b.plot(xs, ys, "o", ms=3.5, color=cmap(i % 20), alpha=0.8)
    corr = (doc.get("ground_truth") or {}).get("emg_force_correlation") or {}
    r = corr.get("mean_r")
    b.set_xlabel("true RF force, mean over range (N)")
    b.set_ylabel("normalised EMG, mean over range (MVC)")
    b.set_title("(b) EMG vs true force, every set (colour: subject)" + ("" if r is None else f"\nwithin-subject sample r = {r:.2f} (mean)"), fontsize=9)
    return fig


# --------------------------------------------------------------------------------------------
# Model and device


def fig7_moment_arm(model: Any, hip_flexion_deg: float = 90.0, exercise_deg: tuple[float, float] = (45.0, 90.0)) -> Figure:
    """Fig. 7: rectus femoris knee moment arm vs knee angle at a fixed hip angle.

    Parameters
    ----------
    model : subjects.model.LegModel
        The nominal model the sessions planned with.
    hip_flexion_deg : float
        Fixed hip flexion, degrees (the seat).
    exercise_deg : (float, float)
        The exercise range, shaded.
    """
    from subjects.moment_arms import moment_arms

    lo, hi = model.validity.knee_flexion_deg
    knee = np.linspace(lo, hi, 241)
    A = moment_arms(model, hip_flexion_deg, knee, 0.0, check=False)
    j = model.muscle_names.index("rectus_femoris")
    fig, ax = plt.subplots(figsize=(5.5, 3.6), layout="constrained")
    # TABLE III signs: knee flexors positive, so the extensor RF is negative; plot its magnitude
    # with the sign stated, as the paper's figure shows a length.
    ax.plot(knee, -A[:, 1, j] * 100.0, color=PROPOSED_COLOR, lw=1.6)
    ax.axvspan(*exercise_deg, color="grey", alpha=0.15, label=f"exercise range {exercise_deg[1]:g}°→{exercise_deg[0]:g}°")
    ax.set_xlabel("knee flexion (deg)")
    ax.set_ylabel("RF knee extension moment arm (cm)")
    ax.set_title(f"Rectus femoris knee moment arm, hip flexion {hip_flexion_deg:g}° ({getattr(model, 'variant', '')} model)", fontsize=9)
    ax.legend(fontsize=8, frameon=False)
    return fig


def _plan_sets(plan: Mapping[str, Any]) -> tuple[list[dict], list[dict]]:
    return list(plan.get("sets", [])), list(plan.get("benchmark", []))


def fig10_actuator_forces(plan: Mapping[str, Any]) -> Figure:
    """Fig. 10: planned actuator force over the exercise range, per set (from ``plan.json``).

    Negative force pulls the leg, resisting the extension. The benchmark sets' constant-torque
    forces are drawn dashed.
    """
    sets, bench = _plan_sets(plan)
    fig, ax = plt.subplots(figsize=(8, 3.8), layout="constrained")
    for i, s in enumerate(sets):
        ax.plot(s["knee_deg"], s["actuator_force_N"], color=SET_COLORS[i % len(SET_COLORS)], lw=1.5, label=f"{s['label']}: f5d = {s['f5d_N']:g} N")
    for b in bench:
        ax.plot(b["knee_deg"], b["actuator_force_N"], color="k", lw=1, ls="--", label=f"{b['label']}: constant {b['constant_torque_Nm']:.1f} N·m")
    limits = plan.get("limits") or {}
    if limits.get("max_pull_N"):
        ax.axhline(-limits["max_pull_N"], color=CONSTANT_COLOR, lw=0.8, ls=":", label="cylinder pull limit")
    if sets:
        k = np.asarray(sets[0]["knee_deg"], dtype=float)
        _knee_axis(ax, k.min(), k.max())
    ax.set_ylabel("actuator force F_K (N)")
    ax.set_title("Planned actuator force (nominal model)", fontsize=9)
    ax.legend(fontsize=7, frameon=False, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return fig


def fig8_constant_torque_rf(plan: Mapping[str, Any]) -> Figure:
    """Fig. 8-style: predicted RF force under the benchmark's constant knee torques.

    The planner's prediction for each constant-torque benchmark set along the range, beside the
    flat f5d it was derived from (the torque at the initial angle, held). Shows the paper's point:
    a constant torque does not give a constant muscle force. From ``plan.json``.
    """
    sets, bench = _plan_sets(plan)
    fig, ax = plt.subplots(figsize=(6, 3.8), layout="constrained")
    for i, b in enumerate(bench):
        col = SET_COLORS[(2 * i + 1) % len(SET_COLORS)]
        ax.plot(b["knee_deg"], b["predicted_rf_N"], color=col, lw=1.6, label=f"{b['label']}: constant {b['constant_torque_Nm']:.1f} N·m")
        ax.axhline(b["f5d_N"], color=col, lw=0.8, ls="--", label=f"f5d = {b['f5d_N']:g} N (proposed)")
    if not bench:
        ax.text(0.5, 0.5, "the plan has no benchmark sets", transform=ax.transAxes, ha="center")
    k = np.asarray((bench or sets or [{"knee_deg": [45.0, 90.0]}])[0]["knee_deg"], dtype=float)
    _knee_axis(ax, k.min(), k.max())
    ax.set_ylabel("predicted RF force (N)")
    ax.set_title("RF force predicted under constant knee torque (nominal model)", fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    return fig


def fig6_tracking(trace: Mapping[str, Any] | None, tracking_rows: Sequence[Mapping[str, Any]]) -> Figure:
    """Fig. 6-style force tracking: one set's forces over time, and the tracking error per set.

    Parameters
    ----------
    trace : dict or None
        ``subject``, ``set_label``, ``t_s``, ``force_reference_N``, ``force_estimated_N``,
        ``force_sensor_N``, ``knee_flexion_deg`` (arrays over part of one set).
    tracking_rows : sequence of dict
        Per subject and set: ``set_label``, ``rms_estimated_N``, ``rms_sensor_N``.
    """
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained", gridspec_kw={"width_ratios": [1.6, 1]})
    if trace is not None and len(trace["t_s"]):
        t = np.asarray(trace["t_s"]) - trace["t_s"][0]
        a.plot(t, trace["force_reference_N"], color="k", lw=1.4, label="reference (plan polynomial)")
        a.plot(t, trace["force_estimated_N"], color=PROPOSED_COLOR, lw=1, label="estimated, eq. (4) from pressures")
        a.plot(t, trace["force_sensor_N"], color=CONSTANT_COLOR, lw=0.8, alpha=0.8, label="load cell")
        a2 = a.twinx()
        a2.plot(t, trace["knee_flexion_deg"], color="grey", lw=0.7, ls=":")
        a2.set_ylabel("knee flexion (deg, dotted)", color="grey")
        a2.grid(False)
        a.set_title(f"(a) {trace['subject']} {trace['set_label']}: actuator force", fontsize=9)
        a.legend(fontsize=7, frameon=False, loc="lower left")
    else:
        a.text(0.5, 0.5, "no device state", transform=a.transAxes, ha="center")
    a.set_xlabel("time in set (s)")
    a.set_ylabel("force (N)")
    labels = sorted({r["set_label"] for r in tracking_rows}, key=lambda s: (not s.startswith("set"), s))
    for i, lab in enumerate(labels):
        est = [r["rms_estimated_N"] for r in tracking_rows if r["set_label"] == lab and r["rms_estimated_N"] is not None]
        sen = [r["rms_sensor_N"] for r in tracking_rows if r["set_label"] == lab and r["rms_sensor_N"] is not None]
        for off, vals, col, name in ((-0.18, est, PROPOSED_COLOR, "estimated − reference"), (0.18, sen, CONSTANT_COLOR, "load cell − reference")):
            if vals:
                b.bar(i + off, np.mean(vals), 0.34, yerr=np.std(vals, ddof=1) if len(vals) > 1 else 0, color=col, alpha=0.75, capsize=3,
                      label=name if i == 0 else None)
    b.set_xticks(range(len(labels)), labels, fontsize=8)
    b.set_ylabel("RMS tracking error over the set (N)")
    b.set_title("(b) tracking error per set, mean ± SD over subjects", fontsize=9)
    if labels:
        b.legend(fontsize=7, frameon=False)
    return fig
