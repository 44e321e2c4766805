"""Fitting the device to a subject, as a lab does before the first set.

The geometry TOML describes the rig for the nominal leg (TABLE II). A real subject's shank is longer
or shorter and their movement reaches further than 90 -> 45 deg (start and end overshoot), so the
lab straps the cuff at the same *fraction* of the subject's shank, sets the chair pivot at the cuff's
height (the cylinder horizontal at the start, as in the nominal set-up) and slides the pivot fore
and aft on the chair's front frame until the rod's travel over the subject's movement sits in the
middle of the stroke. When the travel is longer than the stroke allows (with ``margin_m`` at both
ends), the cuff moves up the shank (a shorter lever travels less) down to the lowest place a cuff
can sit. A subject whose movement cannot be made to fit gets no session (:class:`DeviceFitError`).

The limits come from the geometry TOML's optional ``[fitting]`` table (defaults below):

* ``margin_m`` (0.01): rod travel kept free at each end of the stroke. The nominal set-up leaves
  2 cm at the start and 1.4 cm at the end (geometry.toml).
* ``cuff_range_m`` ([0.12, 0.30]): where a cuff can be strapped below the knee joint centre: not on
  the tibial tuberosity and patellar tendon (~0.1 m), not on the lower calf where the shank tapers.
* ``pivot_slide_m`` ([-0.45, -0.10]): the pivot's fore-aft travel relative to the knee (m, x forward).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from protocol.geometry import DeviceGeometry, cylinder_kinematics, default_geometry_path, rod_position_at_pose_m
from subjects.errors import IsotonicError
from subjects.leg import shank_pose
from subjects.model import LegModel
from subjects.tomlfile import read_toml


class DeviceFitError(IsotonicError):
    """The device cannot be fitted to the subject: the subject gets no session."""


@dataclass(frozen=True)
class FitLimits:
    """What the lab can adjust (see the module doc for the defaults' reasoning)."""

    margin_m: float = 0.01
    cuff_range_m: tuple[float, float] = (0.12, 0.30)
    pivot_slide_m: tuple[float, float] = (-0.45, -0.10)


def load_fit_limits(geometry_path: str | Path | None = None) -> FitLimits:
    """The ``[fitting]`` table of a geometry TOML (``None``: the shipped one); defaults where absent."""
    path = default_geometry_path() if geometry_path is None else Path(geometry_path)
    doc = read_toml(path, "geometry")
    table = doc.get("fitting", {})
    where = f"geometry ({path}) [fitting]"
    if not isinstance(table, dict):
        raise IsotonicError(f"{where}: must be a table")
    d = FitLimits()
    try:
        margin = float(table.get("margin_m", d.margin_m))
        cuff = tuple(float(v) for v in table.get("cuff_range_m", d.cuff_range_m))
        slide = tuple(float(v) for v in table.get("pivot_slide_m", d.pivot_slide_m))
    except (TypeError, ValueError):
        raise IsotonicError(f"{where}: margin_m must be a number, cuff_range_m and pivot_slide_m [low, high] in metres") from None
    if margin < 0 or len(cuff) != 2 or len(slide) != 2 or not (0 < cuff[0] <= cuff[1]) or not slide[0] <= slide[1]:
        raise IsotonicError(f"{where}: need margin_m >= 0, 0 < cuff_range_m[0] <= [1], pivot_slide_m[0] <= [1]")
    return FitLimits(margin, cuff, slide)  # type: ignore[arg-type]


@dataclass(frozen=True)
class DeviceFit:
    """The device as fitted to one subject.

    Attributes
    ----------
    geometry : DeviceGeometry
        The nominal geometry with the fitted cuff and pivot.
    cuff_m : float
        Cuff (rod eye) distance below the knee joint centre along the shank (m).
    pivot_from_knee_m : tuple of 2 floats
        Chair pivot relative to the knee in the seated posture (m, x forward, y up).
    rod_min_m, rod_max_m : float
        The rod's travel over the subject's movement (m), inside ``[margin, stroke - margin]``.
    stroke_m, margin_m : float
    """

    geometry: DeviceGeometry
    cuff_m: float
    pivot_from_knee_m: tuple[float, float]
    rod_min_m: float
    rod_max_m: float
    stroke_m: float
    margin_m: float

    def to_dict(self) -> dict[str, Any]:
        return {"cuff_m": self.cuff_m, "pivot_from_knee_m": list(self.pivot_from_knee_m), "rod_min_m": self.rod_min_m,
                "rod_max_m": self.rod_max_m, "stroke_m": self.stroke_m, "margin_m": self.margin_m}


def _rod_range(geometry: DeviceGeometry, model: LegModel, pose, seated_hip_deg: float) -> tuple[float, float]:
    """Shortest and longest rod position over the posed leg (``subjects.leg.shank_pose``)."""
    x = rod_position_at_pose_m(geometry, model, pose, seated_hip_flexion_deg=seated_hip_deg)
    return float(np.min(x)), float(np.max(x))


def fit_device(
    geometry: DeviceGeometry,
    nominal_model: LegModel,
    subject_model: LegModel,
    knee_flexion_deg,
    hip_flexion_deg,
    ankle_dorsiflexion_deg,
    *,
    seated_hip_flexion_deg: float,
    stroke_m: float,
    limits: FitLimits = FitLimits(),
    who: str = "the subject",
    poses: list | None = None,
) -> DeviceFit:
    """Fit cuff and pivot so the subject's whole movement keeps the rod inside the stroke.

    Parameters
    ----------
    geometry : DeviceGeometry
        The nominal rig (its cuff is for the nominal shank, ``nominal_model``).
    nominal_model, subject_model : LegModel
        The planner's model and the one whose segments place the subject's leg.
    knee_flexion_deg, hip_flexion_deg, ankle_dorsiflexion_deg : array_like, shape (T,)
        Every posture of the subject's movement (degrees, flexion positive), overshoot included.
    seated_hip_flexion_deg : float
        The hip angle at which the device is fitted (the subject as seated).
    stroke_m : float
        Cylinder stroke (m).
    poses : list of ShankPose, optional
        The same postures already posed (:func:`subjects.leg.shank_pose` of ``subject_model``), in
        stretches (one per movement) that concatenate to them: the final check over every sample
        reads them instead of posing the leg again (a session poses each movement once).

    Raises
    ------
    DeviceFitError
        The movement cannot be made to fit (named: the travel it needs and the stroke it has).
    """
    all_knee = np.asarray(knee_flexion_deg, float).ravel()
    all_hip = np.asarray(hip_flexion_deg, float).ravel()
    all_ankle = np.asarray(ankle_dorsiflexion_deg, float).ravel()
    # The search runs on distinct postures to 0.1 deg (a set holds still for seconds; 0.1 deg moves
    # the rod < 0.4 mm); the result is checked on every sample.
    # The rod's eye is on the shank: its position depends on the knee and the hip, not the ankle, so
    # the search runs on distinct (knee, hip) pairs. (np.unique over rows sorts structured records,
    # ~20x slower than over one int64 key.)
    tenths = np.round(np.stack([all_knee, all_hip], axis=1) * 10.0).astype(np.int64)
    lo = tenths.min(axis=0)
    key = (tenths[:, 0] - lo[0]) * (tenths[:, 1].max() - lo[1] + 1) + (tenths[:, 1] - lo[1])
    # np.unique(key, return_index=True)[1] (each distinct key's first sample, in key order) from one
    # pass over a table of the keys where it is not much larger than the samples (~3 ms less than
    # unique's stable sort of a session's ~80 000); the sort otherwise.
    size = int(key.max()) + 1 if key.size else 0
    first = _first_of_each_key(key, size) if 0 < size <= 8 * key.size else np.unique(key, return_index=True)[1]
    knee, hip = tenths[first, 0] / 10.0, tenths[first, 1] / 10.0
    ankle = all_ankle[first]
    # The leg is posed once; the search moves only the device (cuff and pivot).
    pose = shank_pose(subject_model, hip, knee, ankle)
    room = stroke_m - 2.0 * limits.margin_m
    lo_cuff, hi_cuff = limits.cuff_range_m
    fraction = geometry.shank_attach_m / nominal_model.anthropometry.shank_length_m
    cuff = float(np.clip(fraction * subject_model.anthropometry.shank_length_m, lo_cuff, hi_cuff))
    dx0, dy0 = geometry.pivot_from_knee_m
    # The pivot at the cuff's height (nominal: dy = -cuff, the cylinder horizontal at 90 deg).
    height_per_cuff = dy0 / geometry.shank_attach_m

    def placed(c: float, dx: float) -> DeviceGeometry:
        return dataclasses.replace(geometry, shank_attach_m=c, pivot_from_knee_m=(float(dx), float(height_per_cuff * c)))

    def centre_error(c: float, dx: float) -> float:
        a, b = _rod_range(placed(c, dx), subject_model, pose, seated_hip_flexion_deg)
        return 0.5 * (a + b) - 0.5 * stroke_m

    span = np.inf
    for _ in range(8):
        a, b = _rod_range(placed(cuff, dx0), subject_model, pose, seated_hip_flexion_deg)
        span = b - a
        if span <= room:
            break
        # Travel is nearly proportional to the lever: shorten it to fit, with 1 % to spare.
        cuff = cuff * room / span * 0.99
        if cuff < lo_cuff:
            raise DeviceFitError(
                f"the device cannot be fitted to {who}: the movement needs {span * 100:.1f} cm of rod travel even with the cuff "
                f"{lo_cuff * 100:.0f} cm below the knee, more than the {stroke_m * 100:.0f} cm stroke leaves with "
                f"{limits.margin_m * 100:.1f} cm free at each end; the subject is excluded"
            )
    if span > room:
        raise DeviceFitError(f"the device cannot be fitted to {who}: the cuff could not be placed so that the movement fits the stroke")
    # Centre the travel: moving the pivot back lengthens the cylinder at every posture (monotone).
    s_lo, s_hi = limits.pivot_slide_m
    e_back, e_front = centre_error(cuff, s_lo), centre_error(cuff, s_hi)
    if not (e_back >= 0.0 >= e_front):
        where = "back" if e_back < 0 else "forward"
        raise DeviceFitError(
            f"the device cannot be fitted to {who}: with the cuff {cuff * 100:.1f} cm below the knee the pivot would have to move "
            f"further {where} than its {s_lo * 100:.0f} to {s_hi * 100:.0f} cm slide to centre the rod's travel; the subject is excluded"
        )
    # Regula falsi (Illinois) on the bracket: the error is nearly linear in the slide, a few steps.
    a_, b_, ea, eb = s_lo, s_hi, e_back, e_front
    dx = 0.5 * (a_ + b_)
    side = 0
    for _ in range(30):
        dx = b_ - eb * (b_ - a_) / (eb - ea) if eb != ea else 0.5 * (a_ + b_)
        e = centre_error(cuff, dx)
        if abs(e) < 1e-6:
            break
        if (e > 0.0) == (ea > 0.0):
            a_, ea = dx, e
            if side == -1:
                eb *= 0.5
            side = -1
        else:
            b_, eb = dx, e
            if side == 1:
                ea *= 0.5
            side = 1
    fitted = placed(cuff, dx)
    if poses is None:
        rmin, rmax = _rod_range(fitted, subject_model, shank_pose(subject_model, all_hip, all_knee, all_ankle), seated_hip_flexion_deg)
    else:  # the extremes over the stretches are those over their concatenation
        ranges = [_rod_range(fitted, subject_model, p, seated_hip_flexion_deg) for p in poses]
        rmin, rmax = min(r[0] for r in ranges), max(r[1] for r in ranges)
    if rmin < limits.margin_m - 1e-6 or rmax > stroke_m - limits.margin_m + 1e-6:
        raise DeviceFitError(f"the device cannot be fitted to {who}: the rod's travel {rmin * 100:.1f}-{rmax * 100:.1f} cm leaves the stroke's margin")
    return DeviceFit(fitted, cuff, fitted.pivot_from_knee_m, rmin, rmax, float(stroke_m), limits.margin_m)


@njit(cache=True)
def _first_of_each_key(key, size):
    """The index of each distinct value's first occurrence in ``key`` (non-negative ints below
    ``size``), in increasing order of the values: ``np.unique(key, return_index=True)[1]``."""
    first = np.full(size, -1, np.int64)
    for i in range(key.shape[0]):
        if first[key[i]] < 0:
            first[key[i]] = i
    count = 0
    for v in range(size):
        if first[v] >= 0:
            count += 1
    out = np.empty(count, np.int64)
    c = 0
    for v in range(size):
        if first[v] >= 0:
            out[c] = first[v]
            c += 1
    return out


def device_moment_arms(geometry: DeviceGeometry, model: LegModel, knee_grid_deg, *, seated_hip_flexion_deg: float,
                       ankle_dorsiflexion_deg: float | None = None) -> dict[str, list[float]]:
    """The device's joint torques per newton of cylinder force on a knee grid, at the seated hip angle.

    Returns ``knee_deg``, ``knee_Nm_per_N`` and ``hip_Nm_per_N`` (TABLE III signs: a push gives a
    negative knee torque, i.e. extends the knee), and ``ankle_Nm_per_N``: what the analysis needs to
    turn a force profile into the torques on the subject's joints without importing ``protocol``.
    """
    knee = np.asarray(knee_grid_deg, float)
    kin = cylinder_kinematics(geometry, model, knee, seated_hip_flexion_deg, ankle_dorsiflexion_deg, seated_hip_flexion_deg=seated_hip_flexion_deg)
    t = kin.torque_per_N
    return {"knee_deg": knee.tolist(), "hip_Nm_per_N": t[:, 0].tolist(), "knee_Nm_per_N": t[:, 1].tolist(), "ankle_Nm_per_N": t[:, 2].tolist()}
