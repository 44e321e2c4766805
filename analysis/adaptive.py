"""Learning curves of adaptive sessions (``--adapt``): RMS deviation per repetition.

An adaptive session (metadata record ``adapt``, its ``sets`` the labels that adapted) corrects the
proposed sets' force profile after every repetition. Whether that works shows repetition by
repetition: for each set, each repetition's normalised EMG (and, in simulated sessions, the true
rectus femoris force) is binned by knee angle on its own (:func:`analysis.binning.bin_by_angle`, the
analysis's 0.5° bins) and its RMS deviation about its own mean taken
(:func:`analysis.metrics.rms_deviation`, the paper's flatness measure). The adaptive sets' curves
should fall over the set; the open-loop sets of the same sessions (the constant-torque benchmark)
are the reference.

The ``analyze`` document gains ``adaptive`` (one entry per subject and adaptive set: ``subject``,
``set``, ``f5d_N``, ``rmsd_by_rep``, ``true_rf_rmsd_by_rep``, ``last5_true_rf_rmsd_N``, and the
session's update law's ``emg_model`` and ``gain``),
``adaptive_open_loop`` (the same for the open-loop sets of those sessions) and
``adaptive_summary`` (per f5d: the cohort's mean learning curves and the last-five-repetition true-RF
RMS deviation of the adaptive and the constant-torque sets, and their ratio; ``emg_models`` the
EMG models the cohort's sessions adapted with).
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from analysis.binning import BinParams, bin_by_angle
from analysis.metrics import MIN_VALID_BINS, rms_deviation

__all__ = ["LAST_REPS", "adaptive_document", "adaptive_labels", "adaptive_settings", "rmsd_by_rep"]

#: Repetitions at the end of a set over which the learned state is judged (issue 17's target).
LAST_REPS = 5


def adaptive_labels(metadata: Mapping[str, Any] | None) -> tuple[str, ...]:
    """The labels of the sets that adapted, from a session's ``adapt`` metadata record (empty when
    the session ran open loop)."""
    rec = _json((metadata or {}).get("adapt"))
    sets = _json(rec.get("sets")) if isinstance(rec, Mapping) else None
    return tuple(str(s) for s in sets) if isinstance(sets, (list, tuple)) else ()


def adaptive_settings(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    """The update law's settings an adaptive session recorded (``adapt.settings``: ``gain``,
    ``emg_model``, ...), empty for an open-loop session or a recording without them."""
    rec = _json((metadata or {}).get("adapt"))
    settings = _json(rec.get("settings")) if isinstance(rec, Mapping) else None
    return dict(settings) if isinstance(settings, Mapping) else {}


def _json(v: Any) -> Any:
    """A metadata value that may be JSON text, parsed (None where the text is not JSON)."""
    if isinstance(v, str):
        try:
            return json.loads(v)
        except ValueError:
            return None
    return v


def rmsd_by_rep(set_result, channel: str, bins: BinParams = BinParams()) -> list[Optional[float]]:
    """RMS deviation of each repetition's binned ``channel`` (``emg_norm`` or ``rf_force_N``).

    Parameters
    ----------
    set_result : analysis.study.SetResult
    channel : str
    bins : BinParams

    Returns
    -------
    list of float or None, one per repetition in order
        ``None`` where the repetition lacks the channel or covers fewer than ``MIN_VALID_BINS`` bins.
    """
    out: list[Optional[float]] = []
    one_rep = BinParams(width_deg=bins.width_deg, lo_deg=bins.lo_deg, hi_deg=bins.hi_deg, min_samples=bins.min_samples,
                        min_rep_fraction=1.0)
    for rep in sorted(set_result.segments.reps, key=lambda r: r.rep_index):
        y = rep.channels.get(channel)
        if y is None:
            out.append(None)
            continue
        curve = bin_by_angle([rep.knee_deg], [np.asarray(y, float)], one_rep)
        if curve.n_valid < MIN_VALID_BINS:
            out.append(None)
            continue
        v = rms_deviation(curve)
        out.append(v if math.isfinite(v) else None)
    return out


def _last_mean(values: Sequence[Optional[float]], n: int = LAST_REPS) -> Optional[float]:
    tail = [v for v in list(values)[-n:] if v is not None]
    return float(np.mean(tail)) if tail else None


def _entry(subject: str, s, bins: BinParams, settings: Mapping[str, Any]) -> dict[str, Any]:
    emg = rmsd_by_rep(s, "emg_norm", bins)
    has_rf = any("rf_force_N" in r.channels for r in s.segments.reps)
    rf = rmsd_by_rep(s, "rf_force_N", bins) if has_rf else []
    return {
        "subject": subject, "set": s.segments.set_label, "set_index": s.segments.set_index, "method": s.segments.method,
        "f5d_N": s.segments.f5d_N, "rmsd_by_rep": emg, "true_rf_rmsd_by_rep": rf,
        "last5_rmsd": _last_mean(emg), "last5_true_rf_rmsd_N": _last_mean(rf) if rf else None,
        # The session's update law: which EMG-to-force assumption (--adapt-emg-model) and gain.
        "emg_model": settings.get("emg_model"), "gain": settings.get("gain"),
    }


def _mean_curve(curves: Sequence[Sequence[Optional[float]]]) -> list[Optional[float]]:
    n = max((len(c) for c in curves), default=0)
    out = []
    for k in range(n):
        vals = [c[k] for c in curves if k < len(c) and c[k] is not None]
        out.append(float(np.mean(vals)) if vals else None)
    return out


def adaptive_document(results: Sequence[Any], bins: BinParams = BinParams()) -> dict[str, Any]:
    """The ``adaptive``, ``adaptive_open_loop`` and ``adaptive_summary`` keys of the analyze
    document; empty when no session adapted.

    Parameters
    ----------
    results : sequence of analysis.study.SubjectResult
        Each with ``adaptive_sets`` (labels that adapted; empty for an open-loop session).
    bins : BinParams
    """
    adaptive, open_loop = [], []
    for r in results:
        labels = set(getattr(r, "adaptive_sets", ()) or ())
        if not labels:
            continue
        settings = getattr(r, "adapt_settings", None) or {}
        for s in r.sets:
            (adaptive if s.segments.set_label in labels else open_loop).append(_entry(r.subject, s, bins, settings))
    if not adaptive:
        return {}
    summary = []
    for f5d in sorted({e["f5d_N"] for e in adaptive}):
        same = lambda e: math.isclose(e["f5d_N"], f5d, rel_tol=1e-6)  # noqa: E731
        ad = [e for e in adaptive if same(e)]
        ct = [e for e in open_loop if same(e) and e["method"] == "constant_torque"]
        a_last = [e["last5_true_rf_rmsd_N"] for e in ad if e["last5_true_rf_rmsd_N"] is not None]
        c_last = [e["last5_true_rf_rmsd_N"] for e in ct if e["last5_true_rf_rmsd_N"] is not None]
        a_m = float(np.mean(a_last)) if a_last else None
        c_m = float(np.mean(c_last)) if c_last else None
        summary.append({
            "f5d_N": f5d, "sets": sorted({e["set"] for e in ad}), "n": len(ad),
            "emg_models": sorted({str(e["emg_model"]) for e in ad if e["emg_model"] is not None}),
            "rmsd_by_rep": _mean_curve([e["rmsd_by_rep"] for e in ad]),
            "true_rf_rmsd_by_rep": _mean_curve([e["true_rf_rmsd_by_rep"] for e in ad]),
            "constant_torque_rmsd_by_rep": _mean_curve([e["rmsd_by_rep"] for e in ct]) if ct else None,
            "constant_torque_true_rf_rmsd_by_rep": _mean_curve([e["true_rf_rmsd_by_rep"] for e in ct]) if ct else None,
            "last5_true_rf_rmsd_N": a_m,
            "constant_torque_last5_true_rf_rmsd_N": c_m,
            "last5_true_rf_ratio_to_constant": (a_m / c_m) if (a_m is not None and c_m) else None,
        })
    return {"adaptive": adaptive, "adaptive_open_loop": open_loop, "adaptive_summary": summary}


def summary_table_rows(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The report's adaptive table: per f5d, the last five repetitions' true-RF RMS deviation of the
    adaptive sets against the constant-torque sets, and the EMG's."""
    rows = []
    for s in doc.get("adaptive_summary") or []:
        emg = [v for v in (s["rmsd_by_rep"] or [])[-LAST_REPS:] if v is not None]
        rows.append({
            "f5d_N": s["f5d_N"], "sets": " ".join(s["sets"]), "n": s["n"],
            "last5_rmsd_norm_emg": float(np.mean(emg)) if emg else None,
            "last5_true_rf_rmsd_N": s["last5_true_rf_rmsd_N"],
            "constant_torque_last5_true_rf_rmsd_N": s["constant_torque_last5_true_rf_rmsd_N"],
            "ratio_to_constant_torque": s["last5_true_rf_ratio_to_constant"],
        })
    return rows


def fig_learning_curves(doc: Mapping[str, Any]):
    """The learning curve: cohort-mean RMS deviation per repetition of the adaptive sets (one line
    per f5d) against the constant-torque sets (dashed), (a) on the normalised EMG, (b) on the true
    RF force (simulated sessions). ``None`` without adaptive sets."""
    summary = doc.get("adaptive_summary") or []
    if not summary:
        return None
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    has_rf = any(any(v is not None for v in s["true_rf_rmsd_by_rep"]) for s in summary)
    fig = Figure(figsize=(9.0 if has_rf else 4.8, 3.4))
    axes = fig.subplots(1, 2 if has_rf else 1, squeeze=False)[0]
    colors = ["#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#a6761d", "#666666"]
    panels = [("rmsd_by_rep", "constant_torque_rmsd_by_rep", "(a) normalised EMG: RMS deviation")]
    if has_rf:
        panels.append(("true_rf_rmsd_by_rep", "constant_torque_true_rf_rmsd_by_rep", "(b) true RF force: RMS deviation (N)"))
    for ax, (key, ct_key, title) in zip(axes, panels):
        for k, s in enumerate(summary):
            c = colors[k % len(colors)]
            y = np.array([np.nan if v is None else v for v in s[key]], float)
            ax.plot(np.arange(1, y.size + 1), y, "-o", ms=3, color=c, label=f"adaptive {s['f5d_N']:g} N")
            if s.get(ct_key):
                yc = np.array([np.nan if v is None else v for v in s[ct_key]], float)
                ax.plot(np.arange(1, yc.size + 1), yc, "--", color=c, label=f"constant torque {s['f5d_N']:g} N")
        ax.set_xlabel("repetition")
        ax.set_title(title, fontsize=9)
        ax.set_ylim(bottom=0)
    axes[-1].legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return fig
