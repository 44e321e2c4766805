"""Device kinematics: where the cylinder sits, how long it is, and its moment-arm matrix B(theta)
of eq. (2) (the knee AND the hip rows), from an explicit geometry in ``protocol/data/geometry.toml``.

The cylinder's force F_K > 0 pushes (rod extends) and assists knee extension; F_K < 0 pulls and
resists it, as in the paper's Fig. 10. The rod extends as the knee extends.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numba import njit

from subjects.errors import IsotonicError
from subjects.leg import SeatSupport, ShankPose, shank_pose
from subjects.model import LegModel
from subjects.fields import Quantity, Schema, check_document
from subjects.tomlfile import get_number, get_value, read_toml


@dataclass(frozen=True)
class DeviceGeometry:
    """Cylinder mounting and the seated posture (see geometry.toml for every value's reasoning).

    Attributes
    ----------
    hip_flexion_deg, ankle_dorsiflexion_deg : float
        Seated posture the planner assumes (flexion-positive degrees).
    pivot_from_knee_m : tuple of 2 floats
        Chair pivot relative to the knee joint centre in the seated posture (x forward, y up; m).
    shank_attach_m : float
        Rod eye's distance below the knee along the shank (m).
    shank_attach_offset_m : float
        Rod eye's offset from the shank axis, anterior positive (m).
    retracted_length_m : float
        Pivot-to-pivot length at zero rod position (m).
    support : SeatSupport
        What the seat carries of the hip moment.
    """

    hip_flexion_deg: float
    ankle_dorsiflexion_deg: float
    pivot_from_knee_m: tuple[float, float]
    shank_attach_m: float
    shank_attach_offset_m: float
    retracted_length_m: float
    support: SeatSupport

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class CylinderKinematics:
    """The cylinder at one or many postures; arrays of shape (...) unless noted.

    Attributes
    ----------
    length_m : ndarray
        Pivot-to-pivot length.
    rod_position_m : ndarray
        ``length_m - retracted_length_m``.
    direction : ndarray, shape (..., 2)
        Unit vector of a pushing force on the shank (pivot -> rod eye).
    torque_per_N : ndarray, shape (..., 3)
        B(theta) column of the cylinder: joint torques per newton of F_K (hip, knee, ankle; m, TABLE
        III signs). ``torque_per_N[..., 1]`` is negative: a push extends the knee.
    dlength_dknee_m_per_deg : ndarray
        d(length)/d(knee flexion); the rod velocity is this times the knee angular velocity.
    pose : ShankPose or None
        The posed leg (its sines serve :func:`subjects.leg.gravity_torques` at the same postures).
    """

    length_m: np.ndarray
    rod_position_m: np.ndarray
    direction: np.ndarray
    torque_per_N: np.ndarray
    dlength_dknee_m_per_deg: np.ndarray
    #: The posed leg these were computed at (:func:`subjects.leg.shank_pose`), for reuse.
    pose: ShankPose | None = None

    @property
    def knee_moment_arm_m(self) -> np.ndarray:
        """Perpendicular lever of the cylinder about the knee (m, positive)."""
        return -self.torque_per_N[..., 1]

    @property
    def hip_moment_arm_m(self) -> np.ndarray:
        """Hip torque per newton of push (m; negative: a push flexes the hip, a pull extends it)."""
        return self.torque_per_N[..., 0]


def default_geometry_path() -> Path:
    return Path(str(resources.files("protocol") / "data" / "geometry.toml"))


# Every number of a geometry TOML, declared once (issue 14): a knee device on a chair. Lengths are
# bounded by a leg's size (a shank is ~0.4 m; the pivot sits on the chair within about a metre of
# the knee); the seated hip and ankle within the joints' ranges.
GEOMETRY_FIELDS: Schema = {
    "posture": {
        "hip_flexion_deg": Quantity("deg", 0.0, 150.0),
        "ankle_dorsiflexion_deg": Quantity("deg", -60.0, 40.0),
    },
    "cylinder_mount": {
        "pivot_from_knee_m": Quantity("m", -1.0, 1.0, count=2),
        "shank_attach_m": Quantity("m", 0.0, 0.6, low_open=True),
        "shank_attach_offset_m": Quantity("m", -0.3, 0.3),
        "retracted_length_m": Quantity("m", 0.0, 1.5, low_open=True),
    },
    "support": {"device_hip_support": Quantity("", 0.0, 1.0)},
}


def load_geometry(path: str | Path | None = None) -> DeviceGeometry:
    """Load a device geometry TOML (``None``: the shipped one); errors name the bad field."""
    file_path = default_geometry_path() if path is None else Path(path)
    doc = read_toml(file_path, "geometry")
    return geometry_from_dict(doc, source=str(file_path))


def geometry_from_dict(doc: Mapping[str, Any], source: str = "dict") -> DeviceGeometry:
    where = f"geometry ({source})"

    if doc.get("schema_version") != 1:
        raise IsotonicError(f"{where}: schema_version must be 1")
    check_document(doc, GEOMETRY_FIELDS, where)
    posture = get_value(doc, "posture", where)
    mount = get_value(doc, "cylinder_mount", where)
    support = get_value(doc, "support", where)
    wp, wm, ws = f"{where} [posture]", f"{where} [cylinder_mount]", f"{where} [support]"
    pivot = get_value(mount, "pivot_from_knee_m", wm)
    if not (isinstance(pivot, list) and len(pivot) == 2 and all(isinstance(v, (int, float)) for v in pivot)):
        raise IsotonicError(f"{wm}: pivot_from_knee_m must be [dx, dy] in metres")
    carries = get_value(support, "seat_carries_leg_weight", ws)
    if not isinstance(carries, bool):
        raise IsotonicError(f"{ws}: seat_carries_leg_weight must be true or false")
    fraction = get_number(support, "device_hip_support", ws)
    if not 0 <= fraction <= 1:
        raise IsotonicError(f"{ws}: device_hip_support must lie in [0, 1], got {fraction!r}")
    return DeviceGeometry(
        hip_flexion_deg=get_number(posture, "hip_flexion_deg", wp),
        ankle_dorsiflexion_deg=get_number(posture, "ankle_dorsiflexion_deg", wp),
        pivot_from_knee_m=(float(pivot[0]), float(pivot[1])),
        shank_attach_m=get_number(mount, "shank_attach_m", wm, positive=True),
        shank_attach_offset_m=get_number(mount, "shank_attach_offset_m", wm),
        retracted_length_m=get_number(mount, "retracted_length_m", wm, positive=True),
        support=SeatSupport(carries_leg_weight=carries, device_hip_support=fraction),
    )


def chair_pivot_m(geometry: DeviceGeometry, model: LegModel, seated_hip_flexion_deg: float | None = None) -> np.ndarray:
    """The chair pivot in the leg frame, shape (2,).

    The lab fits the device to the subject as seated: the pivot goes where ``pivot_from_knee_m`` puts
    it relative to the knee, in a frame that turns with the seated thigh (``pivot_from_knee_m`` is
    given for a horizontal thigh, hip flexion 90 deg). A subject who sits with the hip at 95 deg thus
    gets the same cylinder line relative to the leg as the nominal one. ``None`` uses the
    geometry's seated hip angle.
    """
    hip = geometry.hip_flexion_deg if seated_hip_flexion_deg is None else float(seated_hip_flexion_deg)
    seated = shank_pose(model, hip, 0.0, geometry.ankle_dorsiflexion_deg)
    tilt = np.deg2rad(hip - 90.0)  # thigh rotated up (counter-clockwise) from horizontal
    c, s = np.cos(tilt), np.sin(tilt)
    dx, dy = geometry.pivot_from_knee_m
    return seated.knee + np.array([c * dx - s * dy, s * dx + c * dy])


def rod_eye_m(geometry: DeviceGeometry, pose) -> np.ndarray:
    """Where the rod's eye sits on the shank (leg frame, m), shape (..., 2), for a
    :class:`subjects.leg.LegPose` or :class:`subjects.leg.ShankPose`: the cuff's distance along the
    shank and its offset anterior."""
    normal = np.stack([-pose.shank_dir[..., 1], pose.shank_dir[..., 0]], axis=-1)  # anterior for a hanging shank
    return pose.knee + geometry.shank_attach_m * pose.shank_dir + geometry.shank_attach_offset_m * normal


def rod_position_at_pose_m(geometry: DeviceGeometry, model: LegModel, pose, *, seated_hip_flexion_deg: float | None = None) -> np.ndarray:
    """``cylinder_kinematics(...).rod_position_m`` (the same numbers) for postures already posed
    with :func:`subjects.leg.shank_pose` (or ``leg_pose``): a search over mounts (``protocol.fitting``) poses the leg
    once and moves only the device."""
    pivot = chair_pivot_m(geometry, model, seated_hip_flexion_deg)
    knee, shank_dir, shape = _pairs(pose.knee), _pairs(pose.shank_dir), np.shape(pose.knee)[:-1]
    out = np.empty(knee.shape[0])
    _rod_positions(knee, shank_dir, geometry.shank_attach_m, geometry.shank_attach_offset_m, float(pivot[0]), float(pivot[1]),
                   geometry.retracted_length_m, out)
    return out.reshape(shape) if shape else out[0]


def _pairs(a) -> np.ndarray:
    """Points or vectors (..., 2) as a contiguous (N, 2) array for the compiled kernels."""
    return np.ascontiguousarray(a, dtype=float).reshape(-1, 2)


# The two kernels below do, sample by sample, the element-wise operations of the array expressions
# they replace (:func:`rod_eye_m`, the span to the pivot, ``np.linalg.norm``'s ``sqrt(x*x + y*y)``,
# :func:`subjects.leg.shank_force_torques`), in their order: the same numbers, without some twenty
# temporary (T, 2) arrays and numpy's slow reductions over an axis of two.


@njit(cache=True)
def _rod_positions(knee, shank_dir, attach, offset, pivot_x, pivot_y, retracted, out):
    """``norm(rod_eye_m - pivot) - retracted`` per sample."""
    for t in range(knee.shape[0]):
        sx, sy = shank_dir[t, 0], shank_dir[t, 1]
        span_x = knee[t, 0] + attach * sx + offset * -sy - pivot_x
        span_y = knee[t, 1] + attach * sy + offset * sx - pivot_y
        out[t] = math.sqrt(span_x * span_x + span_y * span_y) - retracted


@njit(cache=True)
def _cylinder_at_pose(knee, shank_dir, attach, offset, pivot_x, pivot_y, retracted, length, rod, direction, torque, dlength):
    """:func:`cylinder_kinematics`' arrays per sample (the hip joint at the origin)."""
    per_deg = np.pi / 180.0
    for t in range(knee.shape[0]):
        kx, ky = knee[t, 0], knee[t, 1]
        sx, sy = shank_dir[t, 0], shank_dir[t, 1]
        eye_x = kx + attach * sx + offset * -sy
        eye_y = ky + attach * sy + offset * sx
        span_x = eye_x - pivot_x
        span_y = eye_y - pivot_y
        n = math.sqrt(span_x * span_x + span_y * span_y)
        dx = span_x / n
        dy = span_y / n
        length[t] = n
        rod[t] = n - retracted
        direction[t, 0] = dx
        direction[t, 1] = dy
        # shank_force_torques: minus the z-moment of the unit force at the eye about the hip (the
        # origin) and about the knee.
        hx = eye_x - 0.0
        hy = eye_y - 0.0
        torque[t, 0] = -(hx * dy - hy * dx)
        rx = eye_x - kx
        ry = eye_y - ky
        torque[t, 1] = -(rx * dy - ry * dx)
        torque[t, 2] = 0.0
        # The rod eye's velocity per radian of flexion is the clockwise perpendicular (ry, -rx) of r.
        dlength[t] = (ry * dx + -rx * dy) * per_deg


def cylinder_kinematics(
    geometry: DeviceGeometry,
    model: LegModel,
    knee_flexion_deg,
    hip_flexion_deg=None,
    ankle_dorsiflexion_deg=None,
    *,
    seated_hip_flexion_deg: float | None = None,
    pose: ShankPose | None = None,
) -> CylinderKinematics:
    """Cylinder length, direction and B(theta) column at the given postures (degrees, broadcastable).

    Hip and ankle default to the geometry's seated posture. The chair pivot stays where the device
    was fitted (:func:`chair_pivot_m` at ``seated_hip_flexion_deg``; default: the hip angle when a
    single one is given, else the geometry's), so a hip that drifts during a set moves the knee, not
    the pivot. ``pose``: the postures already posed (:func:`subjects.leg.shank_pose` of the same
    angles), so that a session poses each movement once for the fit, the device and the body.
    """
    hip = geometry.hip_flexion_deg if hip_flexion_deg is None else hip_flexion_deg
    ankle = geometry.ankle_dorsiflexion_deg if ankle_dorsiflexion_deg is None else ankle_dorsiflexion_deg
    if seated_hip_flexion_deg is None and np.ndim(hip) == 0:
        seated_hip_flexion_deg = float(hip)
    pivot = chair_pivot_m(geometry, model, seated_hip_flexion_deg)
    if pose is None:
        pose = shank_pose(model, hip, np.asarray(knee_flexion_deg, float), ankle)
    knee, shank_dir, shape = _pairs(pose.knee), _pairs(pose.shank_dir), np.shape(pose.knee)[:-1]
    T = knee.shape[0]
    length, rod, dlength = np.empty(T), np.empty(T), np.empty(T)
    direction, torque = np.empty((T, 2)), np.empty((T, 3))
    _cylinder_at_pose(knee, shank_dir, geometry.shank_attach_m, geometry.shank_attach_offset_m, float(pivot[0]), float(pivot[1]),
                      geometry.retracted_length_m, length, rod, direction, torque, dlength)
    per_sample = (lambda a: a.reshape(shape)) if shape else (lambda a: a[0])  # noqa: E731
    return CylinderKinematics(
        length_m=per_sample(length),
        rod_position_m=per_sample(rod),
        direction=direction.reshape(shape + (2,)),
        torque_per_N=torque.reshape(shape + (3,)),
        dlength_dknee_m_per_deg=per_sample(dlength),
        pose=pose,
    )


def check_stroke(kin: CylinderKinematics, stroke_m: float, knee_flexion_deg: np.ndarray) -> None:
    """Raise :class:`IsotonicError` if the rod would leave [0, stroke] anywhere in the range."""
    x = np.asarray(kin.rod_position_m)
    knee = np.broadcast_to(np.asarray(knee_flexion_deg, float), x.shape)
    bad = (x < 0) | (x > stroke_m)
    if np.any(bad):
        k = float(knee[bad].flat[0])
        raise IsotonicError(
            f"the cylinder's rod would be at {float(x[bad].flat[0]) * 100:.1f} cm at {k:g} deg of knee flexion, "
            f"outside its 0-{stroke_m * 100:.0f} cm stroke; move the chair pivot or the shank cuff "
            "(geometry TOML [cylinder_mount]) or narrow the range"
        )
