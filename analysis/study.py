"""From a cohort folder of session recordings to the ``isotonic analyze`` JSON document.

The chain per session (each step a function of the modules beside this one)::

    raw EMG --emg.stream_envelope--> envelope --emg.mvc_reference/normalise--> fraction of MVC
      --emg.resample_to_clock--> 200 Hz device ticks --segmentation.segment_sets--> sets x reps
      --binning.bin_by_angle--> 0.5° curves --metrics--> per-set mean, RMS deviation, benchmark

and across subjects ``stats.set_statistics`` gives Fig. 13's per-set mean, SD and 95 % CI, the linear
fit against f5d, the paired one-tailed tests (uncorrected and Holm), the repeated-measures ANOVA
(Greenhouse–Geisser), the mixed model's slope and the paper-literal Welch tests; and the benchmark
reduction with its CI.

Recordings are read through ``sessions.reader.read_session`` (`read_for_analysis` keeps only the
channels and columns used), in worker processes for large folders (`analyze_folder_detailed`);
anything with the attributes of `SessionLike` can be analysed with `analyze_sessions` (the tests
build such objects in memory). EMG gaps between blocks are expected (a simulated rest records no
samples) and counted, not reported; a gap inside a practice, MVC or set block is an issue.

Bad input is never turned into a silent NaN: a session that cannot be read or has no MVC trial is
excluded and listed under ``excluded``; a set with missing repetitions or thin angle coverage is
kept with its ``issues``; statistics that cannot be computed are ``null`` with a ``note``; the
document says ``"partial": true`` whenever any of this happened. A folder with nothing usable
raises `IsotonicError`.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence

import numpy as np
import pandas as pd

from analysis.adaptive import adaptive_document, adaptive_labels, adaptive_settings
from analysis.binning import BinnedCurve, BinParams, bin_by_angle
from analysis.emg import EnvelopeParams, contiguous_runs, mvc_reference, normalise, resample_channels_to_clock, resample_to_clock, stream_envelope
from analysis.metrics import (
    MIN_VALID_BINS,
    BenchmarkPair,
    SetMetrics,
    benchmark_pair,
    rms_deviation,
    set_metrics,
)
from analysis.phases import plan_targets, segment_returns, target_curve
from analysis.segmentation import SegmentParams, SetSegments, mvc_windows, segment_sets
from analysis.stats import CI_LEVEL, SetStatistics, benchmark_statistics, set_statistics, summarize
from subjects.errors import IsotonicError

__all__ = [
    "SessionLike",
    "AnalysisParams",
    "SetResult",
    "SubjectResult",
    "find_session_files",
    "analyze_session",
    "summarize_cohort",
    "analyze_sessions",
    "analyze_folder",
    "analyze_folder_detailed",
    "FolderAnalysis",
    "recorded_blocks",
    "read_for_analysis",
    "AnalysisSession",
    "ANALYSIS_COLUMNS",
]

PROPOSED = "proposed"
CONSTANT = "constant_torque"


class SessionLike(Protocol):
    """What the analysis needs of a session (``sessions.reader.Session`` provides it).

    ``device``: DataFrame with ``t_s`` and ``knee_flexion_deg`` at 200 Hz; ``events``: DataFrame of
    ``/events``; ``ground_truth``: DataFrame with ``t_s`` and ``rf_force_N`` or None/empty;
    ``emg_t_s``, ``emg_V``: raw EMG sample times (s) and values (V); ``emg_fs_hz``; ``metadata``:
    dict of the MCAP metadata records; ``subject`` (e.g. ``sub-01``); ``complete``: whether the
    session ended cleanly.
    """

    device: pd.DataFrame
    events: pd.DataFrame
    ground_truth: pd.DataFrame | None
    emg_t_s: np.ndarray
    emg_V: np.ndarray
    emg_fs_hz: float
    metadata: Mapping[str, Any]
    subject: str
    complete: bool


@dataclass(frozen=True)
class AnalysisParams:
    """All processing parameters of one analysis (reported with the results)."""

    envelope: EnvelopeParams = EnvelopeParams()
    segments: SegmentParams = SegmentParams()
    bins: BinParams = BinParams()

    def __post_init__(self) -> None:
        if (self.bins.lo_deg, self.bins.hi_deg) != (self.segments.lo_deg, self.segments.hi_deg):
            raise IsotonicError(
                f"bins span {self.bins.lo_deg:g}-{self.bins.hi_deg:g}° but the concentric phase is "
                f"{self.segments.lo_deg:g}-{self.segments.hi_deg:g}°; make them equal"
            )

    def to_dict(self, fs_hz: float | None = None) -> dict:
        return {
            "envelope": self.envelope.to_dict(),
            "envelope_description": self.envelope.describe(fs_hz),
            "mvc_reference": (
                f"highest mean envelope over any {self.envelope.mvc_window_s:g} s window of the MVC trial(s)"
            ),
            "concentric_phase_deg": [self.segments.start_deg, self.segments.end_deg],
            "bins": self.bins.to_dict(),
            "bin_statistics": "mean and SD (ddof=1) of all samples of all repetitions in the bin",
            "rmsd_definition": (
                "sqrt(mean_k (m_k - mean(m))^2) over the valid 0.5-degree bins k of the binned mean "
                "normalised EMG; population form (divisor K); each bin weighted once"
            ),
            "mean_norm_emg_definition": "mean of the binned mean normalised EMG over the valid bins",
            "min_valid_bins": MIN_VALID_BINS,
            "reduction_definition": "1 - rmsd_proposed / rmsd_constant per subject, over the bins valid in both sets",
            "tests": "paired t-tests, one-tailed; adjacent sets H1: higher f5d -> higher EMG; benchmark H1: rmsd_proposed < rmsd_constant",
        }


@dataclass(frozen=True, eq=False)
class SetResult:
    """One set of one subject: its repetitions, binned curves and metrics."""

    segments: SetSegments
    emg: BinnedCurve
    metrics: SetMetrics
    rf_force: BinnedCurve | None = None  # true RF force (N), simulated subjects only
    # The return (eccentric phase, 45 -> 90 deg; analysis.phases): binned EMG and its metrics.
    eccentric_emg: BinnedCurve | None = None
    eccentric: SetMetrics | None = None
    # The plan's target muscle: its true force binned (simulated subjects) and the desired force per bin.
    target_force: BinnedCurve | None = None
    desired_force_N: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SubjectResult:
    """Everything computed for one session."""

    subject: str
    complete: bool
    emg_fs_hz: float
    mvc_reference_V: float
    sets: tuple[SetResult, ...]
    benchmark: tuple[BenchmarkPair, ...]
    emg_force_r: float | None
    issues: tuple[str, ...] = field(default=())
    n_rest_gaps: int = 0  # EMG gaps between blocks (a simulated rest has no samples): not issues
    # Warnings the session recorded (its /log channel), e.g. a simulated subject that could not meet
    # the demanded torques: findings about the session, not gaps in the analysis (not `partial`).
    recorded_warnings: tuple[str, ...] = field(default=())
    # ``--planning personalized``: the session's ``planning`` record (measured values, skipped sets,
    # the nominal and personalised plans evaluated on the subject's body); None for a nominal plan.
    planning: Mapping[str, Any] | None = None
    # Sets that adapted their profile repetition by repetition (--adapt; analysis.adaptive).
    adaptive_sets: tuple[str, ...] = field(default=())
    # Their update law's recorded settings (``gain``, ``emg_model``, ...); empty when open loop.
    adapt_settings: Mapping[str, Any] = field(default_factory=dict)
    # What `analysis.robustness` needs of the session (metadata and plan), None for a rig session.
    robustness_input: Any = None

    def set_by_label(self, label: str) -> SetResult | None:
        for s in self.sets:
            if s.segments.set_label == label:
                return s
        return None


# --------------------------------------------------------------------------------------------
# One session


def _meta_value(metadata: Mapping[str, Any], record: str, key: str) -> Any:
    """A metadata value; records may be dicts or JSON strings, values strings (MCAP)."""
    rec = metadata.get(record, metadata)
    if isinstance(rec, str):
        try:
            rec = json.loads(rec)
        except ValueError:
            return None
    if not isinstance(rec, Mapping):
        return None
    return rec.get(key)


def _reps_per_set(metadata: Mapping[str, Any]) -> int | None:
    v = _meta_value(metadata or {}, "protocol", "reps_per_set")
    try:
        return int(v) if v is not None else None
    except (TypeError, ValueError):
        return None


def _column(frame: pd.DataFrame | None, name: str, what: str) -> np.ndarray:
    if frame is None or name not in frame.columns:
        raise IsotonicError(f"the session's {what} has no column {name!r}; the recording is damaged or not a session")
    return frame[name].to_numpy(dtype=float)


# Blocks during which the EMG must be continuous: each opens and closes with these event kinds.
_BLOCK_EVENTS = {"practice_start": "practice_end", "mvc_start": "mvc_end", "set_start": "set_end"}


def recorded_blocks(events: pd.DataFrame | None) -> list[tuple[float, float, str]]:
    """Time spans of the practice, MVC and set blocks of a session.

    Parameters
    ----------
    events : DataFrame or None
        The session's ``/events`` (``t_s``, ``kind``, ``set_label``).

    Returns
    -------
    list of (t_start_s, t_end_s, name)
        In time order. A block without its closing event runs to the next block's start or to
        the last event (a session cut off inside a block).
    """
    if events is None or len(events) == 0 or not {"t_s", "kind"} <= set(events.columns):
        return []
    ev = events.sort_values("t_s", kind="stable")
    labels = ev["set_label"] if "set_label" in ev.columns else pd.Series([""] * len(ev), index=ev.index)
    blocks: list[tuple[float, float, str]] = []
    open_kind, t_open, name = None, 0.0, ""
    t_last = float(ev["t_s"].iloc[-1])
    for kind, t, lab in zip(ev["kind"], ev["t_s"].astype(float), labels):
        if open_kind is not None and (kind == _BLOCK_EVENTS[open_kind] or kind in _BLOCK_EVENTS):
            blocks.append((t_open, t, name))
            open_kind = None
        if kind in _BLOCK_EVENTS:
            open_kind, t_open = kind, t
            name = str(lab) if kind == "set_start" and lab else kind.removesuffix("_start")
    if open_kind is not None:
        blocks.append((t_open, t_last, name))
    return blocks


def _gaps_in_blocks(t_emg: np.ndarray, fs_hz: float, events: pd.DataFrame | None, runs: list[slice] | None = None) -> tuple[list[str], int]:
    """Split the EMG gaps of a session into those inside a block and those in rests.

    A simulated rest has no samples at all (the runner skips the time), so a gap between blocks
    is the expected shape of a simulated session, not a fault. A gap that takes away more than
    one and a half sample periods of a practice, MVC or set block is reported: the samples of a
    repetition, or of the MVC reference, are missing there.

    Returns
    -------
    issues : list of str
        One per gap that cuts into a block (the gap's length and where).
    n_rest_gaps : int
        Gaps wholly outside the blocks (not issues).
    """
    runs = contiguous_runs(t_emg, fs_hz) if runs is None else runs
    if len(runs) < 2:
        return [], 0
    blocks = recorded_blocks(events)
    tol = 1.5 / fs_hz
    issues: list[str] = []
    n_rest = 0
    for run in runs[1:]:
        a, b = float(t_emg[run.start - 1]), float(t_emg[run.start])
        hit = [name for (s, e, name) in blocks if min(b, e) - max(a, s) > tol]
        if hit:
            issues.append(f"EMG gap of {b - a:.3f} s at t = {a:.3f} s inside {', '.join(hit)}")
        else:
            n_rest += 1
    return issues, n_rest


def analyze_session(session: SessionLike, params: AnalysisParams = AnalysisParams()) -> SubjectResult:
    """Run the processing chain on one session.

    Parameters
    ----------
    session : SessionLike
    params : AnalysisParams

    Returns
    -------
    SubjectResult

    Raises
    ------
    IsotonicError
        If the session has no EMG, no device state, or no usable MVC trial.
    """
    subject = str(getattr(session, "subject", "") or "unknown")
    issues: list[str] = []
    if not getattr(session, "complete", True):
        issues.append("session did not end cleanly (incomplete recording)")

    t_dev = _column(session.device, "t_s", "device state")
    knee = _column(session.device, "knee_flexion_deg", "device state")
    if t_dev.size == 0:
        raise IsotonicError(f"{subject}: the session holds no device state")
    t_emg = np.asarray(session.emg_t_s, dtype=float)
    x = np.asarray(session.emg_V, dtype=float)
    fs = float(session.emg_fs_hz)
    if x.size == 0:
        raise IsotonicError(f"{subject}: the session holds no raw EMG")

    runs = contiguous_runs(t_emg, fs)
    env, notes = stream_envelope(t_emg, x, fs, params.envelope, runs=runs)
    # stream_envelope notes every gap; only those that cut into a recorded block are issues (see
    # `_gaps_in_blocks`). Its other notes (runs too short to filter) always are.
    issues.extend(n for n in notes if not n.startswith("EMG gap"))
    block_gaps, rest_gaps = _gaps_in_blocks(t_emg, fs, session.events, runs=runs)
    issues.extend(block_gaps)

    # MVC reference: the best sustained second over every MVC trial of the session.
    refs = []
    for t0, t1 in mvc_windows(session.events):
        sel = (t_emg >= t0) & (t_emg <= t1)
        refs.append(mvc_reference(env[sel], fs, params.envelope))
    ref = max(refs)

    channels = {"emg_norm": resample_to_clock(t_emg, normalise(env, ref), t_dev, source_step_s=1.0 / fs)}
    gt = getattr(session, "ground_truth", None)
    has_gt = gt is not None and len(gt) > 0 and "rf_force_N" in gt.columns
    has_target = has_gt and "target_force_N" in gt.columns and bool(np.isfinite(gt["target_force_N"].to_numpy(dtype=float)).any())
    if has_gt:
        # Both ground-truth channels share one clock: resampled together.
        names = ["rf_force_N"] + (["target_force_N"] if has_target else [])
        for name, y in zip(names, resample_channels_to_clock(_column(gt, "t_s", "ground truth"),
                                                            [_column(gt, n, "ground truth") for n in names], t_dev)):
            channels[name] = y

    segs = segment_sets(session.events, t_dev, knee, channels, params.segments, _reps_per_set(session.metadata))
    if not segs:
        issues.append("no sets recorded")
    # The plan the session ran (its targets), and the returns (analysis.phases).
    try:
        targets = plan_targets(getattr(session, "attachments", None))
    except IsotonicError as exc:
        targets = {}
        issues.append(str(exc))
    returns = segment_returns(session.events, t_dev, knee, channels, params.segments)

    results = []
    for seg in segs:
        angles = [r.knee_deg for r in seg.reps]
        emg_curve = bin_by_angle(angles, [r.emg_norm for r in seg.reps], params.bins)
        rf_curve = bin_by_angle(angles, [r.channels["rf_force_N"] for r in seg.reps], params.bins) if has_gt else None
        tgt = targets.get(seg.set_label)
        desired = target_curve(emg_curve, tgt.knee_deg, tgt.desired_force_N) if tgt is not None else None
        metrics = set_metrics(emg_curve, seg.set_label, seg.method, seg.f5d_N, seg.issues,
                              target=desired if tgt is not None and not tgt.constant else None)
        target_curve_N = (bin_by_angle(angles, [r.channels["target_force_N"] for r in seg.reps], params.bins) if has_target else None)
        ecc_curve = ecc = None
        back = returns.get(seg.set_label, [])
        if back:
            ecc_curve = bin_by_angle([r.knee_deg for r in back], [r.emg_norm for r in back], params.bins)
            ecc_target = None
            if tgt is not None and tgt.return_knee_deg is not None:
                shape = target_curve(ecc_curve, tgt.return_knee_deg, tgt.return_desired_force_N)
                flat = np.ptp(tgt.return_desired_force_N) <= 1e-9 * max(abs(float(np.mean(tgt.return_desired_force_N))), 1.0)
                ecc_target = None if flat else shape
            ecc = set_metrics(ecc_curve, seg.set_label, seg.method, seg.f5d_N, (), target=ecc_target)
        results.append(SetResult(seg, emg_curve, metrics, rf_curve, ecc_curve, ecc, target_curve_N, desired))

    bench = []
    for ct in (s for s in results if s.segments.method == CONSTANT):
        match = [
            s for s in results if s.segments.method == PROPOSED and math.isclose(s.segments.f5d_N, ct.segments.f5d_N, rel_tol=1e-6)
        ]
        if not match:
            issues.append(f"constant-torque set {ct.segments.set_label} has no proposed set at f5d = {ct.segments.f5d_N:g} N")
            continue
        try:
            bench.append(benchmark_pair(match[0].emg, ct.emg, ct.segments.f5d_N, match[0].segments.set_label, ct.segments.set_label))
        except IsotonicError as exc:
            issues.append(f"benchmark at f5d = {ct.segments.f5d_N:g} N not computed: {exc}")

    r = None
    if has_gt:
        e = np.concatenate([rep.emg_norm for s in results for rep in s.segments.reps] or [np.zeros(0)])
        f = np.concatenate([rep.channels["rf_force_N"] for s in results for rep in s.segments.reps] or [np.zeros(0)])
        ok = np.isfinite(e) & np.isfinite(f)
        if ok.sum() >= 3 and np.ptp(e[ok]) > 0 and np.ptp(f[ok]) > 0:
            r = float(np.corrcoef(e[ok], f[ok])[0, 1])

    return SubjectResult(
        subject=subject,
        complete=bool(getattr(session, "complete", True)),
        emg_fs_hz=fs,
        mvc_reference_V=float(ref),
        sets=tuple(results),
        benchmark=tuple(bench),
        emg_force_r=r,
        issues=tuple(issues),
        n_rest_gaps=rest_gaps,
        recorded_warnings=tuple(getattr(session, "recorded_warnings", ()) or ()),
        planning=_planning_with_evaluation(session),
        adaptive_sets=adaptive_labels(getattr(session, "metadata", None)),
        adapt_settings=adaptive_settings(getattr(session, "metadata", None)),
        robustness_input=_robustness_input(session),
    )


def _robustness_input(session: SessionLike):
    from analysis.robustness import robustness_input

    return robustness_input(session)


def _planning_with_evaluation(session: SessionLike) -> dict | None:
    """The ``planning`` record of a personalised session, with both plans evaluated on the
    subject's recorded body (:func:`analysis.personalization.personalization_rows`)."""
    rec = _planning_record(getattr(session, "metadata", None) or {})
    if rec is None:
        return None
    from analysis.personalization import personalization_rows

    try:
        rows = personalization_rows(session)
    except IsotonicError:
        rows = None
    rec["evaluation"] = rows or []
    return rec


def _planning_record(metadata: Mapping[str, Any]) -> dict | None:
    """The ``planning`` metadata record with its JSON values parsed (None without one)."""
    rec = metadata.get("planning")
    if not rec:
        return None
    out = {}
    for k, v in dict(rec).items():
        if isinstance(v, str):
            try:
                v = json.loads(v)
            except ValueError:
                pass
        out[k] = v
    return out


def _personalization(results: Sequence[SubjectResult]) -> dict | None:
    """Nominal vs personalised plans on the same subjects' bodies (quasi-static, recorded by each
    session): per set, the cohort mean and SD of the true target force's RMS deviation and of the
    mean |true - desired| under each plan; the sets skipped as infeasible."""
    recs = [(r.subject, r.planning) for r in results if r.planning]
    if not recs:
        return None
    per_set: dict[str, dict[str, list]] = {}
    f5d: dict[str, float] = {}
    for _, rec in recs:
        for row in rec.get("evaluation") or []:
            lab = row["set"]
            f5d.setdefault(lab, float(row["f5d_N"]))
            d = per_set.setdefault(lab, {k: [] for k in ("nominal_true_rmsd_N", "personalized_true_rmsd_N", "nominal_mean_abs_error_N",
                                                         "personalized_mean_abs_error_N")})
            for plan in ("nominal", "personalized"):
                d[f"{plan}_true_rmsd_N"].append((row.get(plan) or {}).get("true_rmsd_N"))
                d[f"{plan}_mean_abs_error_N"].append((row.get(plan) or {}).get("mean_abs_error_N"))
    sets = []
    for lab in sorted(per_set, key=lambda k: (f5d[k], k)):
        entry: dict[str, Any] = {"set": lab, "f5d_N": f5d[lab]}
        for key, vals in per_set[lab].items():
            sm = summarize([np.nan if v is None else float(v) for v in vals])
            entry[key], entry[key + "_sd"], entry["n"] = _f(sm.mean), _f(sm.sd), sm.n
        sets.append(entry)
    mvc = [rec.get("mvc_knee_torque_Nm") for _, rec in recs]
    return {
        "definition": "each session's nominal and personalised plan applied quasi-statically to the simulated subject's own "
                      "recorded body, seat rule and fitted device (analysis.personalization): true_rmsd_N = RMS deviation of the "
                      "true target force from its mean over the range; mean_abs_error_N = mean |true - desired|",
        "n_subjects": len(recs),
        "sets": sets,
        "mvc_from_force_sensor": sum(isinstance(v, (int, float)) for v in mvc),
        "skipped_sets": [{"subject": sub, **d} for sub, rec in recs for d in (rec.get("skipped_sets") or [])],
    }


# --------------------------------------------------------------------------------------------
# The cohort


def _f(v: float | None) -> float | None:
    """JSON-safe float: None for missing or non-finite (never NaN in the document)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _test_dict(t) -> dict:
    d = t.to_dict()
    return {k: (_f(v) if isinstance(v, float) else v) for k, v in d.items()}


def _ci(ci: tuple[float, float] | None) -> list[float | None] | None:
    return None if ci is None else [_f(ci[0]), _f(ci[1])]


def _statistics_json(st: SetStatistics, subjects: Sequence[str]) -> dict:
    """``anova``, ``mixed_model``, ``subject_slopes`` and ``ttests_welch`` of the analyze document.

    Each says which test it is, its correction and its assumptions (the report prints them).
    A statistic that cannot be computed is null with a ``note``; a mixed model that does not
    converge has ``converged: false``, the reason in ``note``, and null estimates and ``p``.
    """
    a = st.anova
    anova = {
        "test": f"one-way repeated-measures ANOVA of mean normalised EMG over the {a.n_levels} proposed sets (pingouin.rm_anova)",
        "correction": "Greenhouse-Geisser: both df multiplied by epsilon; p_corrected is the corrected p",
        "assumptions": "normal residuals; sphericity (equal variances of the differences between sets), which the correction relaxes",
        "F": _f(a.F),
        "df1": a.df1,
        "df2": a.df2,
        "p": _f(a.p),
        "p_corrected": _f(a.p_corrected),
        "epsilon": _f(a.epsilon),
        "epsilon_hf": _f(a.epsilon_hf),
        "eta2_generalized": _f(a.eta2_generalized),
        "sphericity": None if a.sphericity_W is None else {"test": "Mauchly", "W": _f(a.sphericity_W), "p": _f(a.sphericity_p)},
        "n_subjects": a.n_subjects,
        "n_dropped": a.n_dropped,
        "dropped_subjects": [subjects[i] for i in a.dropped],
        "note": a.note,
    }
    m = st.mixed
    mixed = {
        "model": m.model,
        "test": (
            "t test of the fixed slope on subjects - 1 df (the Satterthwaite/Kenward-Roger df for balanced data); "
            "p two-sided, p_one_tailed for H1: slope > 0; p_wald_z is statsmodels' normal-theory p, too small with few subjects"
        ),
        "assumptions": "EMG linear in f5d within each subject; normal random intercepts and slopes (unstructured covariance) and residuals",
        "converged": m.converged,
        "slope_per_N": _f(m.slope_per_N),
        "slope_ci": _ci(m.slope_ci),
        "se_per_N": _f(m.se_per_N),
        "df": m.df,
        "p": _f(m.p),
        "p_one_tailed": _f(m.p_one_tailed),
        "p_wald_z": _f(m.p_wald_z),
        "intercept": _f(m.intercept),
        "sd_intercept": _f(m.sd_intercept),
        "sd_slope_per_N": _f(m.sd_slope_per_N),
        "corr_intercept_slope": _f(m.corr_intercept_slope),
        "residual_sd": _f(m.residual_sd),
        "singular_fit": m.boundary,
        "n_subjects": m.n_subjects,
        "n_obs": m.n_obs,
        "note": m.note,
    }
    sl = st.slopes
    slopes = {k: (_f(v) if isinstance(v, float) else v) for k, v in sl.to_dict().items()}
    slopes["slope_ci"] = _ci(sl.slope_ci)
    welch = {
        "label": (
            "paper-literal alternative: unpaired Welch t-tests between adjacent sets, one-tailed (H1: higher f5d -> higher EMG), "
            "Holm-corrected over the pairs; they ignore the pairing of sets within subjects, so the primary tests are `ttests`"
        ),
        "tests": [
            {"a": x, "b": y, **{k: (_f(v) if isinstance(v, float) else v) for k, v in t.to_dict().items()}, "p_holm": _f(q)}
            for (x, y, t), q in zip(st.welch, st.welch_p_holm)
        ],
    }
    return {"anova": anova, "mixed_model": mixed, "subject_slopes": slopes, "ttests_welch": welch, "ci_level": CI_LEVEL}


def _set_ground_truth(s: SetResult) -> dict | None:
    c = s.rf_force
    if c is None or c.n_valid < MIN_VALID_BINS:
        return None
    m = c.mean[c.valid]
    f5d = s.segments.f5d_N
    return {
        "rf_mean_N": float(m.mean()),
        "rf_mean_error_N": float(m.mean() - f5d),
        # How close to f5d across the range, and how close to constant (its own mean).
        "rf_rms_error_N": float(np.sqrt(np.mean((m - f5d) ** 2))),
        "rf_rmsd_N": rms_deviation(c),
    }


def _eccentric_dict(s: SetResult) -> dict | None:
    """The return's metrics of a set (``None`` when the session marked no return)."""
    if s.eccentric is None:
        return None
    d = s.eccentric.to_dict()
    for k in ("mean_norm_emg", "rmsd_norm_emg", "cv"):
        d[k] = _f(d[k])
    return {k: d[k] for k in ("n_reps", "n_valid_bins", "mean_norm_emg", "rmsd_norm_emg", "cv", "rmsd_reference", "issues")}


def _target_ground_truth(s: SetResult) -> dict | None:
    """The plan's target muscle's true force against its desired force per bin (simulated subjects)."""
    c, want = s.target_force, s.desired_force_N
    if c is None or want is None or c.n_valid < MIN_VALID_BINS:
        return None
    m, d = c.mean[c.valid], want[c.valid]
    return {"target_mean_N": float(m.mean()), "target_mean_abs_error_N": float(np.mean(np.abs(m - d))),
            "target_rms_error_N": float(np.sqrt(np.mean((m - d) ** 2))), "target_rmsd_N": rms_deviation(c)}


def _subject_dict(r: SubjectResult) -> dict:
    sets = []
    for s in r.sets:
        d = s.metrics.to_dict()
        d.update(
            set_index=s.segments.set_index,
            expected_reps=s.segments.expected_reps,
            complete=s.segments.complete,
            ground_truth=_set_ground_truth(s),
            eccentric=_eccentric_dict(s),
            target_ground_truth=_target_ground_truth(s),
        )
        for k in ("mean_norm_emg", "rmsd_norm_emg", "cv"):
            d[k] = _f(d[k])
        sets.append(d)
    return {
        "subject": r.subject,
        "complete": r.complete,
        "emg_fs_hz": r.emg_fs_hz,
        "mvc_reference_V": r.mvc_reference_V,
        "sets": sets,
        "benchmark": [b.to_dict() for b in r.benchmark],
        "emg_force_r": _f(r.emg_force_r),
        "emg_gaps_in_rests": r.n_rest_gaps,
        "issues": list(r.issues),
        "recorded_warnings": list(r.recorded_warnings),
    }


def summarize_cohort(
    results: Sequence[SubjectResult],
    params: AnalysisParams = AnalysisParams(),
    excluded: Sequence[Mapping[str, str]] = (),
) -> dict:
    """The ``analyze`` JSON document from per-subject results.

    Parameters
    ----------
    results : sequence of SubjectResult
        The analysed subjects (at least one).
    params : AnalysisParams
        Reported under ``processing``.
    excluded : sequence of {"source", "reason"}
        Sessions left out, reported under ``excluded``.

    Returns
    -------
    dict
        Keys of the CLI contract — ``n_subjects``, ``sets``, ``r2``, ``ttests`` (each with
        ``p_holm``), ``benchmark``, ``anova``, ``mixed_model`` — plus ``fit``, ``subject_slopes``,
        ``ttests_welch``, ``ci_level``, ``subjects``, ``per_subject``, ``ground_truth``,
        ``processing``, ``excluded``, ``issues`` and ``partial``; ``ci95`` on each set and each
        test, ``reduction_ci95`` on each benchmark level. Values that cannot be computed are None.
        A statistic that cannot be computed (too few subjects, a mixed model that does not
        converge) says why in its ``note``; it is not an issue and does not make the result
        ``partial``, which is about missing or damaged data.
    """
    if not results:
        raise IsotonicError("no subject could be analysed")
    issues: list[str] = []

    # Proposed-method sets across the cohort, in increasing f5d.
    f5d_of: dict[str, float] = {}
    for r in results:
        for s in r.sets:
            if s.segments.method == PROPOSED:
                lab, f = s.segments.set_label, s.segments.f5d_N
                if lab in f5d_of and not math.isclose(f5d_of[lab], f, rel_tol=1e-6):
                    issues.append(f"{r.subject}: {lab} has f5d = {f:g} N, other subjects {f5d_of[lab]:g} N")
                f5d_of.setdefault(lab, f)
    labels = sorted(f5d_of, key=lambda k: (f5d_of[k], k))

    def value(r: SubjectResult, lab: str, attr: str) -> float:
        s = r.set_by_label(lab)
        v = getattr(s.metrics, attr) if s is not None else None
        return np.nan if v is None else float(v)

    def ecc_value(r: SubjectResult, lab: str, attr: str) -> float:
        s = r.set_by_label(lab)
        v = getattr(s.eccentric, attr) if s is not None and s.eccentric is not None else None
        return np.nan if v is None else float(v)

    mean_mat = np.array([[value(r, lab, "mean_norm_emg") for lab in labels] for r in results], dtype=float).reshape(len(results), len(labels))
    rmsd_mat = np.array([[value(r, lab, "rmsd_norm_emg") for lab in labels] for r in results], dtype=float).reshape(len(results), len(labels))

    # Every statistic of the per-subject-per-set table (analysis.stats.set_statistics): the same
    # pure function a power sweep runs on its virtual cohorts.
    st = set_statistics(mean_mat, [f5d_of[lab] for lab in labels], labels)
    sets_out = []
    for j, lab in enumerate(labels):
        m, d = st.summaries[j], summarize(rmsd_mat[:, j])
        if m.n < len(results):
            issues.append(f"{lab}: mean normalised EMG from {m.n} of {len(results)} subjects")
        sets_out.append(
            {
                "set": lab,
                "f5d_N": f5d_of[lab],
                "mean_norm_emg": _f(m.mean),
                "sd_norm_emg": _f(m.sd),
                "n": m.n,
                "mean_rmsd_norm_emg": _f(d.mean),
                "sd_rmsd_norm_emg": _f(d.sd),
                "ci95": _ci(st.means_ci[j]),
            }
        )
        # The return (eccentric phase) next to the extension: cohort mean and SD of each subject's.
        em = summarize([ecc_value(r, lab, "mean_norm_emg") for r in results])
        ed = summarize([ecc_value(r, lab, "rmsd_norm_emg") for r in results])
        sets_out[-1]["eccentric"] = None if em.n == 0 else {
            "mean_norm_emg": _f(em.mean), "sd_norm_emg": _f(em.sd), "n": em.n,
            "mean_rmsd_norm_emg": _f(ed.mean), "sd_rmsd_norm_emg": _f(ed.sd),
        }
        refs = {s.metrics.rmsd_reference for r in results for s in r.sets if s.segments.set_label == lab}
        sets_out[-1]["rmsd_reference"] = refs.pop() if len(refs) == 1 else sorted(refs)

    # Fig. 13: a straight line through the cohort means; also through every subject's point.
    fit, fit_all = st.fit, st.fit_subject_level
    if fit.r2 is None:
        issues.append(f"no linear fit: {fit.note}")

    ttests = []
    for (a, b, t), q in zip(st.adjacent, st.adjacent_p_holm):
        ttests.append({"a": a, "b": b, **_test_dict(t), "p_holm": _f(q)})
        if t.t is None:
            issues.append(f"t-test {a} vs {b}: {t.note}")

    bench_levels = sorted({b.f5d_N for r in results for b in r.benchmark})
    bench_out = []
    for f5d in bench_levels:
        rows = []
        for r in results:
            hit = [b for b in r.benchmark if math.isclose(b.f5d_N, f5d, rel_tol=1e-6)]
            rows.append(hit[0] if hit else None)
        bs = benchmark_statistics(
            [b.rmsd_proposed if b else None for b in rows],
            [b.rmsd_constant if b else None for b in rows],
            [b.reduction if b else None for b in rows],
        )
        sp, sc, sr, test = bs.rmsd_proposed, bs.rmsd_constant, bs.reduction, bs.test  # test H1: rmsd_constant > rmsd_proposed
        bench_out.append(
            {
                "f5d_N": f5d,
                "proposed_set": next((b.proposed_label for b in rows if b), ""),
                "constant_set": next((b.constant_label for b in rows if b), ""),
                "n": sr.n,
                "rmsd_proposed": _f(sp.mean),
                "rmsd_proposed_sd": _f(sp.sd),
                "rmsd_constant": _f(sc.mean),
                "rmsd_constant_sd": _f(sc.sd),
                "reduction": _f(sr.mean),
                "reduction_sd": _f(sr.sd),
                "reduction_ci95": _ci(bs.reduction_ci),
                "ratio_proposed_to_constant": _f(1.0 - sr.mean) if sr.mean is not None else None,
                "test": _test_dict(test),
            }
        )

    gt_out = _cohort_ground_truth(results, labels, f5d_of)

    per_subject = [_subject_dict(r) for r in results]
    for r in results:
        issues.extend(f"{r.subject}: {i}" for i in r.issues)
        for s in r.sets:
            issues.extend(f"{r.subject} {s.segments.set_label}: {i}" for i in s.metrics.issues)
    fs = results[0].emg_fs_hz
    return {
        "n_subjects": len(results),
        "subjects": [r.subject for r in results],
        "sets": sets_out,
        "r2": _f(fit.r2),
        "fit": {
            "x": "f5d_N",
            "y": "mean_norm_emg",
            "slope_per_N": _f(fit.slope),
            "intercept": _f(fit.intercept),
            "r2": _f(fit.r2),
            "n_points": fit.n,
            "r2_subject_level": _f(fit_all.r2),
            "note": fit.note,
        },
        "ttests": ttests,
        **_statistics_json(st, [r.subject for r in results]),
        "benchmark": bench_out,
        "ground_truth": gt_out,
        "personalization": _personalization(results),
        "per_subject": per_subject,
        "processing": params.to_dict(fs),
        "excluded": [dict(e) for e in excluded],
        "issues": issues,
        "recorded_warnings": [f"{r.subject}: {w}" for r in results for w in r.recorded_warnings],
        "partial": bool(excluded) or bool(issues),
        **adaptive_document(results, params.bins),
    }


def _cohort_ground_truth(results: Sequence[SubjectResult], labels: Sequence[str], f5d_of: Mapping[str, float]) -> dict | None:
    """How close the true RF force came to f5d and to constant, per set; EMG-force correlation."""
    if not any(s.rf_force is not None for r in results for s in r.sets):
        return None
    all_labels = list(labels) + sorted({s.segments.set_label for r in results for s in r.sets if s.segments.method != PROPOSED})
    per_set = []
    for lab in all_labels:
        rows = [(r.set_by_label(lab)) for r in results]
        gts = [_set_ground_truth(s) if s is not None else None for s in rows]
        any_set = next((s for s in rows if s is not None), None)
        if any_set is None:
            continue
        entry = {"set": lab, "method": any_set.segments.method, "f5d_N": any_set.segments.f5d_N}
        for key in ("rf_mean_N", "rf_mean_error_N", "rf_rms_error_N", "rf_rmsd_N"):
            s = summarize([g[key] if g else None for g in gts])
            entry[key] = _f(s.mean)
            entry[key + "_sd"] = _f(s.sd)
        entry["n"] = summarize([g["rf_mean_N"] if g else None for g in gts]).n
        per_set.append(entry)
    # The benchmark on the true force: deviation from constant, proposed vs constant torque.
    bench = []
    for f5d in sorted({b.f5d_N for r in results for b in r.benchmark}):
        red = []
        for r in results:
            for b in r.benchmark:
                if not math.isclose(b.f5d_N, f5d, rel_tol=1e-6):
                    continue
                p, c = r.set_by_label(b.proposed_label).rf_force, r.set_by_label(b.constant_label).rf_force
                if p is None or c is None:
                    continue
                common = p.valid & c.valid
                if common.sum() >= MIN_VALID_BINS and rms_deviation(c, common) > 0:
                    red.append(1.0 - rms_deviation(p, common) / rms_deviation(c, common))
        s = summarize(red)
        bench.append({"f5d_N": f5d, "n": s.n, "rf_rmsd_reduction": _f(s.mean), "rf_rmsd_reduction_sd": _f(s.sd)})
    rs = summarize([r.emg_force_r for r in results])
    rvals = [r.emg_force_r for r in results if r.emg_force_r is not None]
    return {
        "sets": per_set,
        "benchmark": bench,
        "emg_force_correlation": {
            "definition": "Pearson r of normalised EMG vs true RF force over all concentric samples of a subject",
            "n": rs.n,
            "mean_r": _f(rs.mean),
            "sd_r": _f(rs.sd),
            "min_r": _f(min(rvals)) if rvals else None,
        },
    }


def analyze_sessions(
    sessions: Iterable[SessionLike],
    params: AnalysisParams = AnalysisParams(),
    excluded: Sequence[Mapping[str, str]] = (),
) -> dict:
    """Analyse sessions already in memory and summarise the cohort.

    A session that fails with `IsotonicError` (no MVC trial, no EMG, ...) is excluded with its
    reason; the others are analysed.

    Raises
    ------
    IsotonicError
        If no session could be analysed.
    """
    results: list[SubjectResult] = []
    excluded = [dict(e) for e in excluded]
    for s in sessions:
        try:
            results.append(analyze_session(s, params))
        except IsotonicError as exc:
            excluded.append({"source": str(getattr(s, "subject", "?")), "reason": str(exc)})
    if not results:
        reasons = "; ".join(f"{e['source']}: {e['reason']}" for e in excluded) or "no sessions given"
        raise IsotonicError(f"no session could be analysed ({reasons})")
    return summarize_cohort(results, params, excluded)


def find_session_files(root: str | Path) -> tuple[list[Path], list[dict]]:
    """First-segment MCAP file of every session under a cohort folder.

    Uses the folder layout owned by ``sessions.layout`` (``DIR/sub-NN/ses-MM/`` holding
    ``sub-NN_ses-MM_task-isotonic[_seg-K].mcap``); the reader is given a session's first segment
    and reads its later ones with it. A session folder whose segments are inconsistent (a missing
    segment number, two sessions in one folder) is reported instead of stopping the analysis.

    Returns
    -------
    files : list of Path
        First segment of each session, sorted by subject and session.
    problems : list of {"source", "reason"}
        Session folders that cannot be read in order.

    Raises
    ------
    IsotonicError
        If the folder does not exist or holds no session at all.
    """
    from sessions.layout import parse_segment_name, session_segments

    root = Path(root)
    if not root.is_dir():
        raise IsotonicError(f"{root} is not a folder; pass the folder a cohort or run was written to")
    files: list[Path] = []
    problems: list[dict] = []
    for folder in sorted(p for p in root.glob("sub-*/ses-*") if p.is_dir()):
        if not any(parse_segment_name(p) for p in folder.iterdir()):
            continue
        try:
            files.append(session_segments(folder)[0])
        except IsotonicError as exc:
            problems.append({"source": str(folder), "reason": str(exc)})
    if not files and not problems:
        raise IsotonicError(
            f"no session recordings (sub-NN/ses-NN/*.mcap) under {root}; record some with "
            "`isotonic cohort --out DIR` or `isotonic run --out DIR`"
        )
    return files, problems


# The device-state and ground-truth columns the analysis and the report use. Decoding a JSON
# channel costs in proportion to the columns built: two thirds of the device state's 16 fields are
# never looked at here, and leaving them out saves about a fifth of the time to read a session.
ANALYSIS_COLUMNS = {
    "device": ("t_s", "knee_flexion_deg", "set_index", "rep_index", "force_reference_N", "force_estimated_N", "force_sensor_N"),
    "ground_truth": ("t_s", "rf_force_N", "target_force_N"),
}


@dataclass
class AnalysisSession:
    """The parts of a recorded session the analysis reads (a `SessionLike`), decoded once.

    Built by `read_for_analysis`; ``device`` and ``ground_truth`` hold only `ANALYSIS_COLUMNS`.
    """

    path: Path
    device: pd.DataFrame
    events: pd.DataFrame
    ground_truth: pd.DataFrame | None
    emg_t_s: np.ndarray
    emg_V: np.ndarray
    emg_fs_hz: float
    metadata: Mapping[str, Any]
    attachments: Mapping[str, bytes]
    subject: str
    complete: bool
    recorded_warnings: tuple[str, ...] = ()


def _recorded_warnings(session: Any) -> tuple[str, ...]:
    """Messages the session logged at warning level or above (foxglove.Log levels 3-5)."""
    log = getattr(session, "log", None)
    if log is None or not len(log) or "level" not in log or "message" not in log:
        return ()
    return tuple(str(m) for m in log.loc[log["level"] >= 3, "message"])


def read_for_analysis(path: str | Path) -> AnalysisSession:
    """Read a session (``sessions.reader.read_session``) and decode what the analysis needs.

    Raises
    ------
    IsotonicError
        As ``read_session``: missing, truncated or damaged files.
    """
    try:
        from sessions.reader import read_session
    except ImportError as exc:  # the reader belongs to another package; say so plainly
        raise IsotonicError(f"cannot read recordings: sessions.reader is unavailable ({exc})") from exc
    s = read_session(path)
    gt = s.decode("ground_truth", ANALYSIS_COLUMNS["ground_truth"])
    return AnalysisSession(
        path=Path(path),
        device=s.decode("device", ANALYSIS_COLUMNS["device"]),
        events=s.events,
        ground_truth=gt if len(gt) else None,
        emg_t_s=s.emg_t_s,
        emg_V=s.emg_V,
        emg_fs_hz=s.emg_fs_hz,
        metadata=s.metadata,
        attachments=s.attachments,
        subject=s.subject or "",
        complete=s.complete,
        recorded_warnings=_recorded_warnings(s),
    )


def _default_reader() -> Callable[[Path], SessionLike]:
    return read_for_analysis


@dataclass
class FolderAnalysis:
    """What `analyze_folder_detailed` found: the JSON document and what the report draws from.

    Attributes
    ----------
    document : dict
        The ``isotonic analyze --json`` document (see `summarize_cohort`).
    results : list of SubjectResult
        Per analysed session, in subject order (binned curves included).
    extras : list
        Per analysed session, what the ``collect`` callable returned (None without one).
    sources : list of Path
        The first segment file of each analysed session.
    timing : dict
        ``wall_s`` of the whole analysis; ``read_s`` and ``process_s`` summed over sessions (in
        parallel runs the sums exceed the wall time); ``jobs`` used.
    robustness_curves : list of dict
        Per subject, body, support rule and f5d, the true RF force along the range under the plan
        and under constant torque (`analysis.robustness.cohort_robustness`).
    """

    document: dict
    results: list[SubjectResult]
    extras: list[Any]
    sources: list[Path]
    timing: dict
    robustness_curves: list = field(default_factory=list)


def _analyze_one(path: Path, *, params: AnalysisParams, read: Callable[[Path], SessionLike], collect: Callable | None) -> tuple:
    """Read, analyse and (optionally) collect one session; never raises for a user-fixable problem.

    Returns ``("ok", result, extra, read_s, process_s)`` or ``("excluded", reason, None, read_s,
    process_s)``. A top-level function so that it can run in a worker process.
    """
    t0 = time.perf_counter()
    try:
        session = read(path)
        # The reader decodes channels lazily: touch them here so that the read time is the
        # read time, whatever the analysis happens to access first.
        session.device, session.events, session.emg_V
    except IsotonicError as exc:
        return "excluded", str(exc), None, time.perf_counter() - t0, 0.0
    except (OSError, ValueError, KeyError, EOFError) as exc:
        # A damaged file the reader did not recognise as such: still a user-fixable problem.
        return "excluded", f"unreadable recording ({type(exc).__name__}: {exc})", None, time.perf_counter() - t0, 0.0
    t1 = time.perf_counter()
    try:
        result = analyze_session(session, params)
    except IsotonicError as exc:
        return "excluded", str(exc), None, t1 - t0, time.perf_counter() - t1
    # The quasi-static robustness evaluation of this subject, here in the worker (analysis.robustness).
    from dataclasses import replace

    from analysis.robustness import evaluated

    result = replace(result, robustness_input=evaluated(result.robustness_input))
    extra = collect(session, result) if collect is not None else None
    return "ok", result, extra, t1 - t0, time.perf_counter() - t1


def analyze_recorded(config: Any, result: Mapping[str, Any], *, params: AnalysisParams = AnalysisParams(),
                     collect: Callable[[SessionLike, SubjectResult], Any] | None = None) -> tuple[str, tuple]:
    """Analyse the session a run just recorded, in the process that recorded it.

    A ``run_cohort(after=...)`` hook (``isotonic study``): ``result["path"]`` is a segment of the
    session; its folder's first segment is read and analysed exactly as
    :func:`analyze_folder_detailed` would (:func:`_analyze_one`). Returns ``(first segment path,
    outcome)`` for its ``analysed`` argument.
    """
    from sessions.layout import session_segments

    first = session_segments(Path(result["path"]).parent)[0]
    return str(first.resolve()), _analyze_one(first, params=params, read=read_for_analysis, collect=collect)


# Below this much recording, starting worker processes costs more than reading the sessions in
# this process: about a second each when spawned (numpy, pandas, Arrow, scipy imports), a few
# hundredths when forked (subjects.workers), where two short sessions are already worth sharing.
_PARALLEL_MIN_BYTES_FORKED = 4 * 2**20
_PARALLEL_MIN_BYTES_SPAWNED = 64 * 2**20


def _share_work(work: Callable[[Path], tuple], files: Sequence[Path], n_workers: int, *, meanwhile: Callable[[], None] | None = None) -> list[tuple]:
    """``[work(f) for f in files]`` on this process and ``n_workers`` worker processes.

    A spawned worker takes a second or two to start (numpy, pandas, Arrow, numba imports; a forked
    one a few hundredths, see :mod:`subjects.workers`), so this process does not wait for them: it works through the files from the back while the workers
    take them from the front, each worker one file at a time (the next is handed over the moment
    it finishes one), until the two ends meet. Which process analyses a file changes nothing in
    the result. An exception in a worker stops the handing out and is raised here. ``meanwhile``
    runs here once the workers have their first files, before this process takes any (what this
    process will need afterwards: the workers take more files while it runs).
    """
    import threading
    from concurrent.futures import ProcessPoolExecutor

    from subjects.workers import worker_context

    outcomes: list[tuple | None] = [None] * len(files)
    cond = threading.Condition()
    front, back, in_flight = 0, len(files), 0
    failures: list[BaseException] = []

    def take_front() -> int | None:  # with cond held
        nonlocal front, in_flight
        if failures or front >= back:
            return None
        front += 1
        in_flight += 1
        return front - 1

    def take_back() -> int | None:  # with cond held
        nonlocal back
        if failures or front >= back:
            return None
        back -= 1
        return back

    # Forked where that is safe (subjects.workers): the workers then start with this process's
    # imports and compiled kernels instead of a second or two of their own. Decided before this
    # function's threads exist: the pool forks all its workers at the first submit.
    ctx = worker_context()
    from subjects.allocator import keep_freed_memory

    # The workers' allocator keeps freed pages (subjects.allocator); a forked one inherits it.
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=keep_freed_memory) as pool:

        def submit(i: int | None) -> None:
            nonlocal in_flight
            if i is None:
                return
            try:
                pool.submit(work, files[i]).add_done_callback(partial(on_done, i))
            except RuntimeError as exc:  # the pool broke (a worker died)
                with cond:
                    failures.append(exc)
                    in_flight -= 1
                    cond.notify_all()

        def on_done(i: int, fut) -> None:
            # Runs in the pool's management thread.
            nonlocal in_flight
            exc = fut.exception()
            with cond:
                in_flight -= 1
                if exc is not None:
                    failures.append(exc)
                else:
                    outcomes[i] = fut.result()
                following = take_front()
                cond.notify_all()
            submit(following)

        for _ in range(n_workers):
            with cond:
                i = take_front()
            submit(i)
        if meanwhile is not None:
            meanwhile()
        while True:
            with cond:
                i = take_back()
            if i is None:
                break
            outcome = work(files[i])
            with cond:
                outcomes[i] = outcome
        with cond:
            cond.wait_for(lambda: in_flight == 0)
    if failures:
        raise failures[0]
    return outcomes  # type: ignore[return-value]


def _default_jobs(files: Sequence[Path]) -> int:
    try:
        size = sum(p.stat().st_size for f in files for p in f.parent.glob("*.mcap"))
    except OSError:
        size = 0
    from subjects.workers import start_method

    if size < (_PARALLEL_MIN_BYTES_FORKED if start_method() == "fork" else _PARALLEL_MIN_BYTES_SPAWNED):
        return 1
    return max(1, min(os.cpu_count() or 1, len(files)))


def analyze_folder_detailed(
    directory: str | Path,
    params: AnalysisParams = AnalysisParams(),
    reader: Callable[[Path], SessionLike] | None = None,
    *,
    jobs: int | None = None,
    collect: Callable[[SessionLike, SubjectResult], Any] | None = None,
    analysed: Mapping[str | Path, tuple] | None = None,
) -> FolderAnalysis:
    """Analyse every session under a cohort folder, keeping the per-subject results.

    Parameters
    ----------
    directory : str or Path
        Cohort folder (``DIR/sub-NN/ses-MM/*.mcap``).
    params : AnalysisParams
    reader : callable, optional
        ``path -> session``; defaults to `read_for_analysis` (``sessions.reader`` underneath).
    jobs : int, optional
        Processes analysing sessions, this one included (default: the CPU count, at most one per
        session, and only this one for less than 64 MB of recordings, 4 MB where workers are
        forked, where starting workers costs more than it saves); see `_share_work`. Only the default reader runs in workers: a reader
        passed in may be a closure over objects in this process, so it is always called here, one
        session at a time.
    collect : callable, optional
        ``(session, result) -> picklable`` called while the session is in memory, for what the
        report needs beyond the metrics (plan, device channels). Must be a module-level function
        when sessions are read in workers.
    analysed : mapping, optional
        First-segment path -> :func:`analyze_recorded` outcome of sessions analysed already, with
        these ``params`` and ``collect``, in the process that recorded them (``isotonic study``);
        the other sessions are analysed here. Ignored with a ``reader`` of your own.

    Returns
    -------
    FolderAnalysis

    Raises
    ------
    IsotonicError
        If the folder holds no session, or none can be analysed, or ``jobs`` < 1.
    """
    t_start = time.perf_counter()
    files, excluded = find_session_files(directory)
    read = reader or _default_reader()
    if jobs is not None and jobs < 1:
        raise IsotonicError(f"--jobs must be at least 1, got {jobs}")
    # Sessions analysed already where they were recorded (``isotonic study``): the same function
    # on the same file, so only the others are read here, and only they decide on workers.
    known = {str(Path(k).resolve()): v for k, v in (analysed or {}).items()} if reader is None else {}
    keys = [str(p.resolve()) for p in files]
    todo = [p for p, k in zip(files, keys) if k not in known]
    n_jobs = _default_jobs(todo) if jobs is None else min(jobs, max(1, len(todo)))
    if read is not read_for_analysis:
        n_jobs = 1
    work = partial(_analyze_one, params=params, read=read, collect=collect)
    if n_jobs > 1:
        from analysis.stats import import_libraries

        # The cohort statistics' libraries, imported here while the workers start on the sessions.
        fresh = _share_work(work, todo, n_jobs - 1, meanwhile=import_libraries)
    else:
        # One session in memory at a time: a raw stream of a whole session is tens of MB, the
        # per-subject result a few hundred kB.
        fresh = [work(path) for path in todo]
    fresh_by_key = dict(zip((k for k in keys if k not in known), fresh))
    outcomes = [known[k] if k in known else fresh_by_key[k] for k in keys]
    results: list[SubjectResult] = []
    extras: list[Any] = []
    sources: list[Path] = []
    read_s = process_s = 0.0
    for path, (status, payload, extra, t_read, t_proc) in zip(files, outcomes):
        read_s += t_read
        process_s += t_proc
        if status == "ok":
            results.append(payload)
            extras.append(extra)
            sources.append(path)
        else:
            # A reader's message names the file already: the source says it once.
            excluded.append({"source": str(path), "reason": str(payload).removeprefix(f"{path}: ")})
    if not results:
        reasons = "; ".join(f"{e['source']}: {e['reason']}" for e in excluded)
        raise IsotonicError(f"no session under {directory} could be analysed ({reasons})")
    t_sum = time.perf_counter()
    doc = summarize_cohort(results, params, excluded)
    # Subjects the device could not be fitted to have no session, only their participants.tsv row.
    doc["excluded"].extend(excluded_participants(directory, {r.subject for r in results}))
    from analysis.robustness import cohort_robustness

    doc["robustness"], curves = cohort_robustness(r.robustness_input for r in results)
    inputs = [r.robustness_input for r in results if r.robustness_input is not None]
    if inputs:
        doc["simulated_body"] = {"bodies": sorted({i.body for i in inputs if i.body}), "supports": sorted({i.support for i in inputs if i.support})}
    process_s += time.perf_counter() - t_sum
    timing = {"wall_s": time.perf_counter() - t_start, "read_s": read_s, "process_s": process_s, "jobs": n_jobs}
    return FolderAnalysis(doc, results, extras, sources, timing, curves)


def excluded_participants(directory: str | Path, analysed: set[str] = frozenset()) -> list[dict]:
    """Rows of ``participants.tsv`` with an ``excluded_reason`` (subjects who got no session), as
    ``excluded`` entries ``{"source", "subject", "reason"}``."""
    from sessions.layout import read_participants

    out = []
    for row in read_participants(directory):
        reason = row.get("excluded_reason")
        sub = str(row.get("participant_id"))
        if reason and sub not in analysed:
            out.append({"source": "participants.tsv", "subject": sub, "reason": str(reason)})
    return out


def analyze_folder(
    directory: str | Path,
    params: AnalysisParams = AnalysisParams(),
    reader: Callable[[Path], SessionLike] | None = None,
    *,
    jobs: int | None = None,
) -> dict:
    """Analyse every session under a cohort folder (the ``isotonic analyze DIR --json`` document).

    Parameters
    ----------
    directory : str or Path
        Cohort folder (``DIR/sub-NN/ses-MM/*.mcap``).
    params : AnalysisParams
    reader : callable, optional
        ``path -> session``; defaults to `read_for_analysis` (``sessions.reader`` underneath).
    jobs : int, optional
        Processes analysing sessions, this one included (see `analyze_folder_detailed`).

    Returns
    -------
    dict
        See `summarize_cohort`. Sessions that cannot be read (damaged file) or analysed are listed
        under ``excluded`` with the reason.

    Raises
    ------
    IsotonicError
        If the folder holds no session, or none can be analysed.
    """
    return analyze_folder_detailed(directory, params, reader, jobs=jobs).document
