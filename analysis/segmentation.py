"""Cut the recording into sets and the concentric phase of each repetition (90° to 45° of flexion).

The runner brackets each repetition with ``rep_start`` / ``rep_end`` events and each set with
``set_start`` / ``set_end`` (``docs/recording.md``). A repetition's samples are the device ticks
inside its event window whose knee angle lies in the range of motion, so a subject who starts a
little above 90° or overshoots 45° contributes exactly the paper's range.

The events are read with a small state machine in time order, which is what makes interrupted
recordings usable: a repetition without its ``rep_end`` (fault, crash, ``resume``) is dropped, a set
restarted after a resumption replaces its interrupted attempt, and every such decision is written
to the set's ``issues`` rather than taken silently.
"""

from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import pandas as pd

from subjects.errors import IsotonicError

__all__ = ["SegmentParams", "Repetition", "SetSegments", "mvc_windows", "segment_sets"]

# Events that end any repetition in progress without completing it.
_INTERRUPTING = {"fault", "resume", "session_end", "session_start"}
_REQUIRED_COLUMNS = ("t_s", "kind", "set_index", "set_label", "method", "f5d_N", "rep_index")


@dataclass(frozen=True)
class SegmentParams:
    """Range of motion of the concentric phase.

    Attributes
    ----------
    start_deg, end_deg : float
        Knee flexion at the start and end of the concentric phase, degrees (the paper's 90 -> 45).
    coverage_tolerance_deg : float
        A repetition whose angles stop short of either end by more than this is noted in the set's
        issues (its samples still count; the binning flags bins with too few repetitions).
    """

    start_deg: float = 90.0
    end_deg: float = 45.0
    coverage_tolerance_deg: float = 2.0

    def __post_init__(self) -> None:
        if not self.start_deg > self.end_deg:
            raise IsotonicError(
                f"concentric phase must run from a larger to a smaller flexion angle, got {self.start_deg} -> {self.end_deg}"
            )

    @property
    def lo_deg(self) -> float:
        """Smaller knee angle of the range, degrees."""
        return self.end_deg

    @property
    def hi_deg(self) -> float:
        """Larger knee angle of the range, degrees."""
        return self.start_deg


@dataclass(frozen=True, eq=False)
class Repetition:
    """Concentric phase of one repetition on the device clock.

    Attributes
    ----------
    rep_index : int
        0-based repetition number within the set (from the events).
    t_s : ndarray, shape (n,)
        Tick times, s since session start.
    knee_deg : ndarray, shape (n,)
        Knee flexion, degrees, within [end_deg, start_deg].
    channels : mapping of str to ndarray, shape (n,)
        Signals cut alongside, e.g. ``"emg_norm"`` (normalised EMG, fraction of MVC) and
        ``"rf_force_N"`` (true rectus femoris force of a simulated subject, N).
    """

    rep_index: int
    t_s: np.ndarray
    knee_deg: np.ndarray
    channels: Mapping[str, np.ndarray]

    @property
    def emg_norm(self) -> np.ndarray:
        """Normalised EMG, fraction of MVC, shape (n,)."""
        return self.channels["emg_norm"]


@dataclass(frozen=True, eq=False)
class SetSegments:
    """All usable repetitions of one set.

    Attributes
    ----------
    set_index : int
        Position of the set in the session's order (0-based).
    set_label : str
        ``set1`` ... ``set5`` (proposed method) or ``ct200`` ... (constant-torque benchmark).
    method : str
        ``proposed`` or ``constant_torque``.
    f5d_N : float
        Desired rectus femoris force of the set, N.
    reps : tuple of Repetition
        Completed repetitions, in order.
    expected_reps : int or None
        Repetitions the protocol asked for, when known.
    ended : bool
        Whether the set's ``set_end`` was recorded.
    issues : tuple of str
        What was missing or discarded.
    """

    set_index: int
    set_label: str
    method: str
    f5d_N: float
    reps: tuple[Repetition, ...]
    expected_reps: int | None
    ended: bool
    issues: tuple[str, ...] = field(default=())

    @property
    def n_reps(self) -> int:
        """Number of usable repetitions."""
        return len(self.reps)

    @property
    def complete(self) -> bool:
        """True when the set ended and has every expected repetition, with no issue noted."""
        return self.ended and not self.issues and (self.expected_reps is None or self.n_reps >= self.expected_reps)


_EventRow = namedtuple("_EventRow", _REQUIRED_COLUMNS)


def _event_rows(ev: pd.DataFrame):
    """The rows of an events table as named tuples of its required columns' Python values: what
    ``itertuples`` gives of them, without pandas' access to an Arrow string column value by value
    (a session's few hundred events: 2 ms -> 0.4 ms a pass)."""
    return map(_EventRow._make, zip(*(ev[c].tolist() for c in _REQUIRED_COLUMNS)))


def _check_events(events: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in _REQUIRED_COLUMNS if c not in events.columns]
    if missing:
        raise IsotonicError(f"the events table lacks column(s) {', '.join(missing)}; the recording is damaged")
    return events.sort_values("t_s", kind="stable").reset_index(drop=True)


def mvc_windows(events: pd.DataFrame) -> list[tuple[float, float]]:
    """Time windows of the MVC trials (``mvc_start`` to the next ``mvc_end``).

    Parameters
    ----------
    events : DataFrame
        The session's events (columns of ``docs/recording.md``).

    Returns
    -------
    list of (float, float)
        ``(t_start_s, t_end_s)`` of each complete MVC trial, in order.

    Raises
    ------
    IsotonicError
        If the session holds no complete MVC trial.
    """
    ev = _check_events(events)
    windows: list[tuple[float, float]] = []
    start: float | None = None
    for kind, t in zip(ev["kind"], ev["t_s"]):
        if kind == "mvc_start":
            start = float(t)
        elif kind == "mvc_end" and start is not None:
            if float(t) > start:
                windows.append((start, float(t)))
            start = None
        elif kind in _INTERRUPTING:
            start = None
    if not windows:
        raise IsotonicError(
            "the session has no complete MVC trial (mvc_start ... mvc_end), so its EMG cannot be normalised; "
            "re-run the subject's MVC trial"
        )
    return windows


def _cut(
    t_s: np.ndarray,
    knee_deg: np.ndarray,
    channels: Mapping[str, np.ndarray],
    t0: float,
    t1: float,
    rep_index: int,
    params: SegmentParams,
) -> Repetition:
    # Events are logged on the same tick clock as the device state, so a half-open window
    # [t0, t1] of ticks is exactly the repetition.
    i0, i1 = np.searchsorted(t_s, [t0, t1], side="left")
    i1 = max(i1, i0)
    if i1 < t_s.size and t_s[i1] == t1:
        i1 += 1
    sl = slice(int(i0), int(i1))
    k = knee_deg[sl]
    keep = (k >= params.lo_deg) & (k <= params.hi_deg) & np.isfinite(k)
    return Repetition(
        rep_index=rep_index,
        t_s=t_s[sl][keep],
        knee_deg=k[keep],
        channels={name: np.asarray(v)[sl][keep] for name, v in channels.items()},
    )


def segment_sets(
    events: pd.DataFrame,
    t_s: np.ndarray,
    knee_deg: np.ndarray,
    channels: Mapping[str, np.ndarray],
    params: SegmentParams = SegmentParams(),
    expected_reps: int | None = None,
) -> list[SetSegments]:
    """Sets and their concentric repetitions.

    Parameters
    ----------
    events : DataFrame
        Columns ``t_s``, ``kind``, ``set_index``, ``set_label``, ``method``, ``f5d_N``, ``rep_index``.
    t_s : ndarray, shape (n,)
        Device tick times, s, increasing.
    knee_deg : ndarray, shape (n,)
        Knee flexion at each tick, degrees.
    channels : mapping of str to ndarray, shape (n,)
        Signals on the same ticks to cut alongside (e.g. ``"emg_norm"``).
    params : SegmentParams
    expected_reps : int, optional
        Repetitions per set the protocol asked for; fewer are noted as an issue.

    Returns
    -------
    list of SetSegments
        One per set label, in the order the sets were (last) started. A set restarted after an
        interruption appears once, as its last attempt.
    """
    ev = _check_events(events)
    t_s = np.asarray(t_s, dtype=float)
    knee_deg = np.asarray(knee_deg, dtype=float)
    if t_s.shape != knee_deg.shape or t_s.ndim != 1:
        raise IsotonicError("device times and knee angles must be 1-D arrays of equal length")
    for name, v in channels.items():
        if np.shape(v) != t_s.shape:
            raise IsotonicError(f"channel {name!r} has shape {np.shape(v)}, expected {t_s.shape}")
    if t_s.size > 1 and np.any(np.diff(t_s) <= 0):
        raise IsotonicError("device tick times are not strictly increasing; the recording is damaged")

    done: dict[str, SetSegments] = {}
    order: list[str] = []
    cur: dict | None = None  # the set in progress
    rep_open: tuple[int, float] | None = None  # (rep_index, t_start)

    def close_set(ended: bool, why: str | None = None) -> None:
        nonlocal cur, rep_open
        if cur is None:
            return
        issues = list(cur["issues"])
        if rep_open is not None:
            issues.append(f"repetition {rep_open[0]} has no rep_end; dropped")
            rep_open = None
        if not ended:
            issues.append(why or "set has no set_end")
        reps = tuple(cur["reps"])
        if expected_reps is not None and len(reps) < expected_reps:
            issues.append(f"{len(reps)} of {expected_reps} repetitions recorded")
        label = cur["label"]
        if label in done:
            issues.insert(0, "set was restarted; the earlier attempt was discarded")
            order.remove(label)
        done[label] = SetSegments(
            set_index=cur["index"],
            set_label=label,
            method=cur["method"],
            f5d_N=cur["f5d"],
            reps=reps,
            expected_reps=expected_reps,
            ended=ended,
            issues=tuple(issues),
        )
        order.append(label)
        cur = None

    for row in _event_rows(ev):
        kind = row.kind
        if kind == "set_start":
            if cur is not None:
                close_set(False, "set interrupted by the start of another set")
            # A reader may give missing strings as None/NaN; an unlabelled set is still kept.
            label = "" if pd.isna(row.set_label) else str(row.set_label)
            cur = {
                "index": int(row.set_index),
                "label": label or f"set-index-{int(row.set_index)}",
                "method": "" if pd.isna(row.method) else str(row.method),
                "f5d": float(row.f5d_N),
                "reps": [],
                "issues": [],
            }
        elif kind == "set_end":
            if cur is not None:
                close_set(True)
        elif kind == "rep_start":
            if cur is None:
                continue  # practice repetitions happen outside sets
            if rep_open is not None:
                cur["issues"].append(f"repetition {rep_open[0]} has no rep_end; dropped")
            rep_open = (int(row.rep_index), float(row.t_s))
        elif kind == "rep_end":
            if cur is None or rep_open is None:
                continue
            if int(row.rep_index) != rep_open[0]:
                cur["issues"].append(f"rep_end {int(row.rep_index)} does not match rep_start {rep_open[0]}; dropped")
                rep_open = None
                continue
            rep = _cut(t_s, knee_deg, channels, rep_open[1], float(row.t_s), rep_open[0], params)
            rep_open = None
            if rep.t_s.size == 0:
                cur["issues"].append(f"repetition {rep.rep_index} has no samples between {params.start_deg:g}° and {params.end_deg:g}°")
                continue
            lo, hi = float(rep.knee_deg.min()), float(rep.knee_deg.max())
            if hi < params.hi_deg - params.coverage_tolerance_deg or lo > params.lo_deg + params.coverage_tolerance_deg:
                cur["issues"].append(f"repetition {rep.rep_index} covers only {hi:.1f}° to {lo:.1f}°")
            for name, v in rep.channels.items():
                n_bad = int(np.count_nonzero(~np.isfinite(v)))
                if n_bad:
                    cur["issues"].append(f"repetition {rep.rep_index}: {name} missing on {n_bad} of {v.size} samples")
            cur["reps"].append(rep)
        elif kind in _INTERRUPTING and cur is not None:
            if rep_open is not None:
                cur["issues"].append(f"repetition {rep_open[0]} interrupted by {kind}; dropped")
                rep_open = None
            # After a fault or a resumption the runner may carry on with the same set; only the
            # start or end of a session closes it.
            if kind in ("session_start", "session_end"):
                close_set(False, f"set interrupted by {kind}")
    close_set(False, "recording ends inside the set")
    return [done[label] for label in order]
