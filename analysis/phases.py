"""The return movement and the plan's own targets: what the analysis needs beyond the concentric,
constant-force case of the paper.

* **Return (eccentric) phase.** The session brackets each repetition's return, 45 to 90 degrees of
  flexion, with ``return_start`` / ``return_end`` (``docs/recording.md``; the controller's phase on
  the measured knee). :func:`segment_returns` cuts those windows of a set like
  :func:`analysis.segmentation.segment_sets` cuts the extensions (ticks inside the window and the
  range of motion).
* **The target of a set.** Every session carries the plan it ran (attachment ``plan.json``, the
  planner's ``desired_force_N`` per knee angle of each set and of its return).
  :func:`plan_targets` reads it; the analysis never imports ``protocol``. A constant profile's
  ideal EMG curve is flat; a ramp's or a table's is not, so a set is measured against its own
  target (:func:`analysis.metrics.rms_deviation_from_target`): the RMS deviation of the binned normalised EMG from
  the target's shape scaled to the curve's mean. For a constant target that is the paper's index,
  the deviation from the curve's own mean (:func:`analysis.metrics.rms_deviation`); EMG is taken as
  proportional to the target's force over the range, the same assumption that makes a flat EMG
  curve the sign of a constant force.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from analysis.binning import BinnedCurve
from analysis.metrics import rms_deviation_from_target
from analysis.segmentation import Repetition, SegmentParams, _check_events, _cut, _event_rows
from subjects.errors import IsotonicError

__all__ = ["SetTarget", "plan_targets", "target_curve", "rms_deviation_from_target", "segment_returns", "PLAN_ATTACHMENT"]

PLAN_ATTACHMENT = "plan.json"
# Relative spread (max - min over mean) below which a target counts as constant.
_FLAT = 1e-9


@dataclass(frozen=True)
class SetTarget:
    """A set's desired target-muscle force, from the plan attached to the session.

    Attributes
    ----------
    label, muscle : str
    profile : dict
        The plan file's profile object (``kind`` and its values).
    knee_deg, desired_force_N : ndarray, shape (M,)
        The extension's grid and desired force (N).
    return_knee_deg, return_desired_force_N : ndarray, shape (M,), or None
        The return's (None when the device released the leg on the return).
    return_mode : str
        ``planned``, ``hold`` or ``release``.
    """

    label: str
    muscle: str
    profile: dict
    knee_deg: np.ndarray
    desired_force_N: np.ndarray
    return_knee_deg: np.ndarray | None
    return_desired_force_N: np.ndarray | None
    return_mode: str

    @property
    def constant(self) -> bool:
        d = self.desired_force_N
        return bool(np.ptp(d) <= _FLAT * max(abs(float(np.mean(d))), 1.0))


def _set_target(d: Mapping[str, Any], muscle: str, return_mode: str) -> SetTarget:
    knee = np.asarray(d["knee_deg"], float)
    desired = np.asarray(d.get("desired_force_N") or np.full(knee.shape, float(d["f5d_N"])), float)
    ecc = d.get("eccentric")
    if ecc is not None:
        rk = np.asarray(ecc["knee_deg"], float)
        rd = np.asarray(ecc.get("desired_force_N") or np.full(rk.shape, float(ecc["f5d_N"])), float)
    elif d.get("return_mode", return_mode) == "release":
        rk = rd = None
    else:  # a version-1 plan held the extension's force on the return
        rk, rd = knee[::-1], desired[::-1]
    return SetTarget(
        label=str(d["label"]), muscle=str(d.get("muscle") or muscle), profile=dict(d.get("profile") or {"kind": "constant", "force_N": float(d["f5d_N"])}),
        knee_deg=knee, desired_force_N=desired, return_knee_deg=rk, return_desired_force_N=rd,
        return_mode=str(d.get("return_mode", return_mode)),
    )


@functools.lru_cache(maxsize=4)
def _parsed_plan(raw: bytes | str) -> Any:
    return json.loads(raw.decode("utf-8") if isinstance(raw, (bytes, bytearray)) else raw)


def attached_plan(attachments: Mapping[str, bytes] | None) -> Any:
    """The session's attached plan (``plan.json``) parsed, or None without one: parsed once per
    attachment however many steps of the analysis read it (the plan's sets and the robustness
    evaluation), so the document returned is shared: read it, never modify it.

    Raises
    ------
    ValueError
        The attachment is not JSON.
    """
    raw = (attachments or {}).get(PLAN_ATTACHMENT)
    if raw is None:
        return None
    return _parsed_plan(raw if isinstance(raw, (bytes, str)) else bytes(raw))


def plan_targets(attachments: Mapping[str, bytes] | None) -> dict[str, SetTarget]:
    """Per set label (proposed and benchmark sets), its target from the session's attached plan;
    empty when the session carries no plan.

    Raises
    ------
    IsotonicError
        An attached plan that is not valid JSON or lacks a set's angles.
    """
    try:
        doc = attached_plan(attachments)
        if doc is None:
            return {}
        muscle = str(doc.get("muscle") or "rectus_femoris")
        mode = str(doc.get("return_mode") or "hold")
        return {t.label: t for t in (_set_target(d, muscle, mode) for d in [*doc.get("sets", []), *doc.get("benchmark", [])])}
    except (ValueError, KeyError, TypeError) as exc:
        raise IsotonicError(f"the session's attached {PLAN_ATTACHMENT} is damaged ({type(exc).__name__}: {exc})") from None


def target_curve(curve: BinnedCurve, knee_deg: np.ndarray, desired_force_N: np.ndarray) -> np.ndarray:
    """The desired force at each bin centre of ``curve`` (N), shape (n_bins,), linear between the
    plan's grid angles (held beyond them)."""
    k = np.asarray(knee_deg, float)
    d = np.asarray(desired_force_N, float)
    order = np.argsort(k)
    return np.interp(curve.centers_deg, k[order], d[order])


def segment_returns(
    events: pd.DataFrame,
    t_s: np.ndarray,
    knee_deg: np.ndarray,
    channels: Mapping[str, np.ndarray],
    params: SegmentParams = SegmentParams(),
) -> dict[str, list[Repetition]]:
    """Per set label, the returns (eccentric phase) of its repetitions.

    Parameters
    ----------
    events : DataFrame
        The session's events; ``return_start`` / ``return_end`` inside ``set_start`` ... ``set_end``.
    t_s, knee_deg : ndarray, shape (n,)
        Device ticks (s) and knee flexion (deg).
    channels : mapping of str to ndarray, shape (n,)
        Signals to cut alongside (e.g. ``emg_norm``).
    params : SegmentParams
        The range of motion (the return runs it the other way).

    Returns
    -------
    dict of str to list of Repetition
        Returns of the last attempt of each set (a set restarted after a resumption replaces its
        earlier returns); a return without its ``return_end`` is dropped. Sessions recorded before
        the return was marked give an empty dict.
    """
    ev = _check_events(events)
    out: dict[str, list[Repetition]] = {}
    label: str | None = None
    open_at: tuple[int, float] | None = None
    for row in _event_rows(ev):
        kind = row.kind
        if kind == "set_start":
            label = "" if pd.isna(row.set_label) else str(row.set_label)
            out[label] = []
            open_at = None
        elif kind == "set_end":
            label, open_at = None, None
        elif kind == "return_start" and label is not None:
            open_at = (int(row.rep_index), float(row.t_s))
        elif kind == "return_end" and label is not None and open_at is not None:
            if int(row.rep_index) == open_at[0]:
                rep = _cut(t_s, knee_deg, channels, open_at[1], float(row.t_s), open_at[0], params)
                if rep.t_s.size:
                    out[label].append(rep)
            open_at = None
        elif kind in ("fault", "resume", "session_end", "session_start"):
            open_at = None
    return {k: v for k, v in out.items() if v}
