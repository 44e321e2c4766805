"""Planar kinematics of the seated leg and the joint torques of external forces: gravity g(theta)
of eq. (3), and any force applied to the shank (the device's B(theta) builds on this).

Frame: the sagittal plane seen from the subject's right, x forward, y up, origin at the hip joint
centre. The pelvis is fixed (the paper's Fig. 3: "the pelvis is assumed to be fixed in place as a
wall") with the trunk upright, so hip flexion is the thigh's angle from the downward vertical.

Joint-torque sign convention (TABLE III's, and the one used everywhere in eq. (1)-(3)): positive is
hip extension, knee flexion and ankle plantarflexion. In this frame all three are clockwise
rotations of the distal segment, so a torque in this convention is minus the z-moment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from subjects.errors import IsotonicError
from subjects.model import LegModel


@dataclass(frozen=True)
class LegPose:
    """Positions (m) and unit vectors of one or many postures; every array has shape (..., 2).

    ``thigh_dir`` points hip->knee, ``shank_dir`` knee->ankle, ``foot_dir`` ankle->toes.
    """

    hip: np.ndarray
    knee: np.ndarray
    ankle: np.ndarray
    thigh_dir: np.ndarray
    shank_dir: np.ndarray
    foot_dir: np.ndarray
    thigh_com: np.ndarray
    shank_com: np.ndarray
    foot_com: np.ndarray


def _unit(angle_from_down_rad: np.ndarray) -> np.ndarray:
    a = np.asarray(angle_from_down_rad)
    out = np.empty(a.shape + (2,))
    # Computed contiguous and then copied, as np.stack did (numpy may pick another sin/cos loop for
    # a strided output).
    out[..., 0] = np.sin(a)
    out[..., 1] = -np.cos(a)
    return out


@dataclass(frozen=True)
class ShankPose:
    """The part of a :class:`LegPose` a device on the shank needs: ``hip``, ``knee`` (m) and
    ``shank_dir``, shape (..., 2), the same numbers :func:`leg_pose` gives; and ``thigh_dir``, whose
    sines :func:`gravity_torques` reuses at the same postures."""

    hip: np.ndarray
    knee: np.ndarray
    shank_dir: np.ndarray
    thigh_dir: np.ndarray


def _angles(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg):
    return np.broadcast_arrays(
        np.deg2rad(np.asarray(hip_flexion_deg, float)),
        np.deg2rad(np.asarray(knee_flexion_deg, float)),
        np.deg2rad(np.asarray(ankle_dorsiflexion_deg, float)),
    )


def _thigh_and_shank(model: LegModel, h: np.ndarray, k: np.ndarray):
    thigh_dir, shank_dir = _unit(h), _unit(h - k)
    hip = np.zeros(h.shape + (2,))
    knee = hip + model.anthropometry.thigh_length_m * thigh_dir
    return hip, knee, thigh_dir, shank_dir


def shank_pose(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg) -> ShankPose:
    """:func:`leg_pose` without the foot and the centres of mass (what the device's kinematics
    use), for the same broadcast shape."""
    h, k, _ = _angles(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
    hip, knee, thigh_dir, shank_dir = _thigh_and_shank(model, h, k)
    return ShankPose(hip=hip, knee=knee, shank_dir=shank_dir, thigh_dir=thigh_dir)


def leg_pose(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg) -> LegPose:
    """Joint and centre-of-mass positions for flexion-positive angles (degrees, broadcastable)."""
    h, k, a = _angles(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
    an = model.anthropometry
    hip, knee, thigh_dir, shank_dir = _thigh_and_shank(model, h, k)
    shank_angle = h - k
    foot_angle = shank_angle + np.pi / 2 + a
    foot_dir = _unit(foot_angle)
    ankle = knee + an.shank_length_m * shank_dir
    foot_com_dir = _unit(foot_angle - np.deg2rad(an.foot_com_angle_deg))
    return LegPose(
        hip=hip,
        knee=knee,
        ankle=ankle,
        thigh_dir=thigh_dir,
        shank_dir=shank_dir,
        foot_dir=foot_dir,
        thigh_com=hip + an.thigh_com_m * thigh_dir,
        shank_com=knee + an.shank_com_m * shank_dir,
        foot_com=ankle + an.foot_com_m * foot_com_dir,
    )


def _moment_z(point: np.ndarray, about: np.ndarray, force: np.ndarray) -> np.ndarray:
    r = point - about
    return r[..., 0] * force[..., 1] - r[..., 1] * force[..., 0]


def gravity_torques(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, *,
                    pose: "LegPose | ShankPose | None" = None) -> np.ndarray:
    """Gravity torque vector g(theta) of eq. (3).

    ``pose``: these postures already posed for ``model`` (:func:`shank_pose` or :func:`leg_pose` of
    the same angles, e.g. the device's cylinder kinematics): the thigh's and the shank's sines are
    taken from its unit vectors instead of computed again (the same numbers).

    Returns
    -------
    ndarray, shape (..., 3)
        Torques of the segments' weights about hip, knee and ankle (N m, TABLE III signs: a positive
        hip value pulls the hip into extension, a positive knee value into flexion). The muscles must
        supply ``-g`` when nothing else acts.
    """
    # torque (TABLE III sign) = -z = m g (x_com - x_joint): only the horizontal coordinates of the
    # :func:`leg_pose` points count, so only the sines of its angles are taken (not the cosines, nor
    # the foot's own direction), and :func:`_gravity_from_sines` does its arithmetic in one pass.
    h, k, a = _angles(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
    an = model.anthropometry
    shank_angle = h - k
    foot_angle = shank_angle + np.pi / 2 + a
    if pose is None:
        sin_thigh, sin_shank = np.sin(h), np.sin(shank_angle)
    else:  # _unit's first component is np.sin of the same angles
        if np.shape(pose.thigh_dir)[:-1] != h.shape or np.shape(pose.shank_dir)[:-1] != h.shape:
            raise IsotonicError(f"the pose given to gravity_torques has shape {np.shape(pose.thigh_dir)[:-1]}, the angles {h.shape}")
        sin_thigh, sin_shank = pose.thigh_dir[..., 0], pose.shank_dir[..., 0]
    sin_foot_com = np.sin(foot_angle - np.deg2rad(an.foot_com_angle_deg))
    g = an.gravity_m_per_s2
    w_thigh, w_shank, w_foot = an.thigh_mass_kg * g, an.shank_mass_kg * g, an.foot_mass_kg * g
    shape = np.shape(sin_thigh)
    out = np.empty(shape + (3,))
    flat = lambda x: np.ascontiguousarray(x, dtype=float).reshape(-1)  # noqa: E731
    _gravity_from_sines(flat(sin_thigh), flat(sin_shank), flat(sin_foot_com), an.thigh_length_m, an.thigh_com_m, an.shank_length_m,
                        an.shank_com_m, an.foot_com_m, w_thigh, w_shank, w_foot, w_thigh + w_shank + w_foot, out.reshape(-1, 3))
    return out


@njit(cache=True)
def _gravity_from_sines(sin_thigh, sin_shank, sin_foot_com, thigh_length, thigh_com, shank_length, shank_com, foot_com,
                        w_thigh, w_shank, w_foot, w_all, out):
    """:func:`gravity_torques` of the segments' sines, sample by sample: the element-wise operations
    of :func:`leg_pose`'s horizontal coordinates (the hip at 0) and of the torques, in their order."""
    for t in range(sin_thigh.shape[0]):
        hip = 0.0
        knee = hip + thigh_length * sin_thigh[t]
        ankle = knee + shank_length * sin_shank[t]
        thigh_c = hip + thigh_com * sin_thigh[t]
        shank_c = knee + shank_com * sin_shank[t]
        foot_c = ankle + foot_com * sin_foot_com[t]
        out[t, 0] = w_thigh * thigh_c + w_shank * shank_c + w_foot * foot_c - w_all * hip
        out[t, 1] = w_shank * (shank_c - knee) + w_foot * (foot_c - knee)
        out[t, 2] = w_foot * (foot_c - ankle)


def shank_force_torques(pose: "LegPose | ShankPose", point: np.ndarray, force_dir: np.ndarray) -> np.ndarray:
    """Joint torques of a unit force applied to the shank: the column of B(theta) for that force.

    Parameters
    ----------
    pose : LegPose
    point : ndarray, shape (..., 2)
        Where the force acts on the shank (m, leg frame).
    force_dir : ndarray, shape (..., 2)
        Unit vector of the force on the shank.

    Returns
    -------
    ndarray, shape (..., 3)
        Torque per newton about hip, knee and ankle (m, TABLE III signs). The ankle entry is zero:
        the force acts proximal to the ankle.
    """
    tau_hip = -_moment_z(point, pose.hip, force_dir)
    tau_knee = -_moment_z(point, pose.knee, force_dir)
    return np.stack([tau_hip, tau_knee, np.zeros_like(tau_hip)], axis=-1)


@dataclass(frozen=True)
class SeatSupport:
    """What the seat carries of the external hip moment; the muscles carry the rest.

    Attributes
    ----------
    carries_leg_weight : bool
        The thigh rests on the seat, so the hip moment of the leg's own weight goes into the seat.
        False takes eq. (3) literally with the pelvis fixed and the thigh free.
    device_hip_support : float
        Fraction (0..1) of the device's hip-*extension* moment (one that presses the thigh into the
        seat) carried by the seat. 0 is the paper's eq. (3). A seat cannot pull, so a device moment
        that lifts the thigh is always left to the muscles.
    """

    carries_leg_weight: bool = True
    device_hip_support: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.device_hip_support <= 1.0:
            from subjects.errors import IsotonicError

            raise IsotonicError(f"device_hip_support must lie in [0, 1], got {self.device_hip_support!r}")


def muscle_torque_demand(gravity_Nm: np.ndarray, device_Nm: np.ndarray, support: SeatSupport) -> np.ndarray:
    """tau_MUSCLE from eq. (3), tau_MUSCLE + g + tau_ACTUATOR = 0, with what the seat carries removed.

    Parameters
    ----------
    gravity_Nm, device_Nm : ndarray, shape (..., 3)
        g(theta) and tau_ACTUATOR = B(theta) F (hip, knee, ankle; N m, TABLE III signs).
    support : SeatSupport

    Returns
    -------
    ndarray, shape (..., 3)
        The torques the muscles must produce (N m, TABLE III signs).
    """
    gravity_Nm = np.asarray(gravity_Nm, float)
    device_Nm = np.asarray(device_Nm, float)
    external = gravity_Nm + device_Nm
    hip_total = external[..., 0]
    carried = support.device_hip_support * np.maximum(device_Nm[..., 0], 0.0)
    if support.carries_leg_weight:
        carried = carried + gravity_Nm[..., 0]
    # The seat only pushes: it carries at most the extension moment actually applied.
    carried = np.minimum(carried, np.maximum(hip_total, 0.0))
    external = np.concatenate([(hip_total - carried)[..., None], external[..., 1:]], axis=-1)
    return -external
