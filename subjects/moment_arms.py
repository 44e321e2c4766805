"""Moment arms A(theta) of TABLE III, vectorised over postures.

User-facing angles are flexion-positive degrees (hip flexion, knee flexion, ankle dorsiflexion).
:func:`table3_angles_rad` is the one place that converts them to TABLE III's internal angles
(theta_H = -hip flexion, theta_K = -knee flexion, theta_A = ankle dorsiflexion; radians). See
``shared/paper/model-notes.md``.

Sign convention of the result (TABLE III's): positive entries are knee flexors, hip extensors and
plantarflexors; a muscle's contribution to a joint torque is ``A[joint, muscle] * f[muscle]``.
"""

from __future__ import annotations

import numpy as np

from subjects.errors import IsotonicError
from subjects.model import JOINTS, LegModel, evaluate_term


def table3_angles_rad(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg) -> np.ndarray:
    """Flexion-positive degrees -> TABLE III internal angles.

    Parameters
    ----------
    hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg : array_like, broadcastable
        Hip flexion, knee flexion (0 = straight leg) and ankle dorsiflexion (0 = neutral foot), degrees.

    Returns
    -------
    ndarray, shape (..., 3)
        ``[theta_H, theta_K, theta_A]`` in radians, TABLE III convention.
    """
    h, k, a = np.broadcast_arrays(
        np.asarray(hip_flexion_deg, float), np.asarray(knee_flexion_deg, float), np.asarray(ankle_dorsiflexion_deg, float)
    )
    return np.stack([-np.deg2rad(h), -np.deg2rad(k), np.deg2rad(a)], axis=-1)


def check_posture(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg) -> None:
    """Raise :class:`IsotonicError` if any angle lies outside the model's validity ranges."""
    v = model.validity
    for label, values, (lo, hi) in (
        ("hip flexion", hip_flexion_deg, v.hip_flexion_deg),
        ("knee flexion", knee_flexion_deg, v.knee_flexion_deg),
        ("ankle dorsiflexion", ankle_dorsiflexion_deg, v.ankle_dorsiflexion_deg),
    ):
        arr = np.asarray(values, float)
        if not np.all(np.isfinite(arr)):
            raise IsotonicError(f"{label} must be a finite number of degrees")
        bad = (arr < lo - 1e-9) | (arr > hi + 1e-9)
        if np.any(bad):
            worst = float(arr[bad].flat[0])
            raise IsotonicError(
                f"{label} {worst:g} deg is outside the model's range [{lo:g}, {hi:g}] deg, where "
                "TABLE III's moment-arm fits are meaningful; give an angle inside it (flexion positive)"
            )


def moment_arms(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, *, check: bool = True) -> np.ndarray:
    """The moment-arm matrix A(theta) of eq. (1) for one or many postures.

    Parameters
    ----------
    model : LegModel
    hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg : array_like, broadcastable to shape (...)
        Flexion-positive degrees.
    check : bool
        Refuse angles outside ``model.validity`` (default). Internal callers that already checked
        may pass False.

    Returns
    -------
    ndarray, shape (..., 3, 9)
        Rows hip, knee, ankle; columns the muscles in TABLE I order; metres, TABLE III signs,
        multiplied by ``model.moment_arm_scale``.
    """
    values, joints, muscles = moment_arm_terms(model, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, check=check)
    out = np.zeros(values.shape[1:] + (3, len(model.muscles)))
    for v, j, i in zip(values, joints, muscles):
        out[..., j, i] = v
    if model.moment_arm_scale != 1.0:
        out *= model.moment_arm_scale
    return out


def moment_arm_terms(model: LegModel, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, *,
                     check: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The elements of A(theta) that TABLE III defines, term by term, for a caller that places them
    itself (:class:`subjects.body.NineMuscleBody` writes them straight into its OpenSim rows).

    Returns
    -------
    values : ndarray, shape (m, ...)
        Each term at the postures (m, TABLE III signs), *before* ``model.moment_arm_scale``: the
        numbers :func:`moment_arms` places before it scales.
    joints, muscles : ndarray of int, shape (m,)
        Each term's row (``JOINTS``) and column (TABLE I order) in :func:`moment_arms`.
    """
    if check:
        check_posture(model, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
    theta = table3_angles_rad(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
    names = model.muscle_names
    joints = np.array([JOINTS.index(t.joint) for t in model.moment_arms], np.int64)
    muscles = np.array([names.index(t.muscle) for t in model.moment_arms], np.int64)
    values = np.empty((len(joints),) + theta.shape[:-1])
    for q, (t, j) in enumerate(zip(model.moment_arms, joints)):
        values[q] = _evaluate(t.form, t.params, theta[..., j])
    return values, joints, muscles


def structural_mask(model: LegModel) -> np.ndarray:
    """Boolean (3, 9): which elements of A(theta) TABLE III defines (the rest are zero everywhere)."""
    mask = np.zeros((3, len(model.muscles)), bool)
    for term in model.moment_arms:
        mask[JOINTS.index(term.joint), model.muscle_names.index(term.muscle)] = True
    return mask


def _evaluate(form: str, params: tuple[float, float, float], theta: np.ndarray) -> np.ndarray:
    # One definition of the TABLE III forms: subjects.model checks a file's terms with it too.
    return evaluate_term(form, params, theta)
