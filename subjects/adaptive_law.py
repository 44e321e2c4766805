"""The adaptive mode's update law, shared by the device and the analysis (issue 17).

The law itself is described in :mod:`protocol.adaptive` (P-type iterative learning control with a
Q-filter, a dead band, a step limit and force limits; Arimoto et al. 1984, Bristow et al. 2006). It
lives here, in ``subjects`` (which imports no other package of the project), because two parts use
the SAME function: the session (``protocol.adaptive`` re-exports it and the session runs it between
repetitions) and the robustness evaluation (``analysis.robustness`` iterates it against each body's
quasi-static response), and ``analysis`` never imports ``protocol``.

Besides the law, three pieces both sides need:

* :func:`hill_force_factor`: the ``hill`` EMG-to-force assumption (``--adapt-emg-model hill``): a
  NOMINAL Hill model of the rectus femoris, generic published parameters, never the simulated
  subject's own body table;
* :func:`subject_force_limits_N`: the subject-feasibility clamp (the knee-extension moment the
  profile demands stays within a safe fraction of the planner model's maximal knee-extension moment);
* :func:`plan_force_limits_N`: the plan's force limits (cylinder capacity, the plan's own largest
  pull and push);
* :func:`nominal_sensitivity`: the planner's ∂f_target/∂F (the law's S).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.ndimage import gaussian_filter1d

from subjects.errors import IsotonicError

__all__ = [
    "EMG_MODELS", "SAFE_MVC_FRACTION", "AdaptSettings", "AdaptUpdate", "NominalHill", "hill_force_factor", "nominal_sensitivity",
    "plan_force_limits_N", "subject_force_limits_N", "update_profile", "update_profiles",
]

#: The EMG-to-force assumptions of the update (``--adapt-emg-model``); the first is the default.
EMG_MODELS = ("proportional", "hill")


@dataclass(frozen=True)
class AdaptSettings:
    """Parameters of the update law (see the module docstring).

    Attributes
    ----------
    gain : float
        Learning gain L, dimensionless, in (0, 2).
    max_step_N : float
        Largest change of the actuator force per repetition and bin, N.
    smoothing_deg : float
        Standard deviation of the Gaussian Q-filter across angle, degrees.
    dead_band : float
        Relative EMG deviation (fraction of the repetition's mean envelope) below which a bin is not
        corrected: the binned envelope's noise level over one repetition (synthetic and real surface
        EMG both show 3-5 % bin-to-bin scatter of a 2 Hz envelope over 0.5° bins).
    min_sensitivity : float
        Smallest |∂f_target/∂F| at which a bin is corrected.
    min_valid_fraction : float
        Fewest bins with EMG, as a fraction of the range, for a repetition to update the profile.
    emg_model : str
        How the binned envelope stands for the target's force (``--adapt-emg-model``, one of
        :data:`EMG_MODELS`): ``proportional`` (force proportional to the envelope at every angle)
        or ``hill`` (the envelope times a nominal Hill model's force-length and force-velocity
        factors, :func:`hill_force_factor`).
    """

    gain: float = 0.5
    max_step_N: float = 20.0
    smoothing_deg: float = 2.0
    dead_band: float = 0.03
    min_sensitivity: float = 0.05
    min_valid_fraction: float = 0.6
    emg_model: str = "proportional"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain) and 0.0 < self.gain < 2.0):
            raise IsotonicError(f"--adapt-gain must be a number above 0 and below 2, got {self.gain!r}")
        for name in ("max_step_N", "smoothing_deg", "min_sensitivity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise IsotonicError(f"adaptive {name} must be a positive finite number, got {v!r}")
        if not (np.isfinite(self.dead_band) and 0 <= self.dead_band < 1):
            raise IsotonicError(f"adaptive dead_band must be in [0, 1), got {self.dead_band!r}")
        if self.emg_model not in EMG_MODELS:
            raise IsotonicError(f"--adapt-emg-model must be one of {', '.join(EMG_MODELS)}, got {self.emg_model!r}")
        if not 0 < self.min_valid_fraction <= 1:
            raise IsotonicError(f"adaptive min_valid_fraction must be in (0, 1], got {self.min_valid_fraction!r}")


@dataclass(frozen=True)
class AdaptUpdate:
    """One repetition's update.

    Attributes
    ----------
    actuator_force_N : ndarray, shape (G,)
        The profile for the next repetition on the plan's angle grid (the old one when ``skipped``).
    step_N : ndarray, shape (G,)
        The change applied, N.
    error : ndarray, shape (G,)
        The relative EMG shape error per grid angle (NaN where the repetition had no EMG).
    skipped : str or None
        Why the profile was left unchanged, or None.
    """

    actuator_force_N: np.ndarray
    step_N: np.ndarray
    error: np.ndarray
    skipped: Optional[str] = None


def update_profile(
    actuator_force_N: np.ndarray,
    binned_emg: np.ndarray,
    desired_force_N: np.ndarray,
    sensitivity: np.ndarray,
    grid_knee_deg: np.ndarray,
    *,
    force_limits_N: tuple[float, float],
    settings: AdaptSettings = AdaptSettings(),
) -> AdaptUpdate:
    """The profile for the next repetition (the ILC law of the module docstring).

    Parameters
    ----------
    actuator_force_N : ndarray, shape (G,)
        The profile used in this repetition, on the plan's grid.
    binned_emg : ndarray, shape (G,)
        This repetition's normalised envelope per grid angle (:func:`binned_envelope`); NaN = no data.
    desired_force_N : ndarray, shape (G,)
        The target muscle's desired force (its shape is the target; a constant gives a flat target).
    sensitivity : ndarray, shape (G,)
        ∂f_target/∂F_actuator of the planner's model, dimensionless.
    grid_knee_deg : ndarray, shape (G,)
        The grid, evenly spaced.
    force_limits_N : (low, high)
        The actuator force the profile must stay within, N: floats, or arrays of shape (G,) for
        limits that change along the range (the subject-feasibility clamp,
        :func:`subject_force_limits_N`).
    settings : AdaptSettings

    Returns
    -------
    AdaptUpdate
    """
    F = np.asarray(actuator_force_N, dtype=float)
    E = np.asarray(binned_emg, dtype=float)
    fd = np.asarray(desired_force_N, dtype=float)
    S = np.asarray(sensitivity, dtype=float)
    if not (F.shape == E.shape == fd.shape == S.shape == np.shape(grid_knee_deg)) or F.ndim != 1:
        raise IsotonicError("adaptive update: profile, EMG, desired force, sensitivity and grid must share one shape (G,)")
    lo, hi = force_limits_N
    valid = np.isfinite(E)
    nan_error = np.full(F.shape, np.nan)
    if valid.mean() < settings.min_valid_fraction:
        return AdaptUpdate(F.copy(), np.zeros_like(F), nan_error, f"EMG in only {valid.mean():.0%} of the range")
    e_mean = float(E[valid].mean())
    if not e_mean > 0:
        return AdaptUpdate(F.copy(), np.zeros_like(F), nan_error, "EMG envelope has no positive level")
    shape = fd / fd.mean()
    err = np.where(valid, E / e_mean - shape, np.nan)
    # Dead band: deviations within the envelope's noise are not corrected.
    err_db = np.sign(err) * np.clip(np.abs(err) - settings.dead_band, 0.0, None)
    responds = np.abs(S) >= settings.min_sensitivity
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = np.where(valid & responds, -settings.gain * err_db * fd.mean() / S, 0.0)
    # Q-filter: zero-phase Gaussian across angle, as a normalised convolution so that bins without
    # data (or without sensitivity) neither pull their neighbours to zero nor receive a correction
    # from far away.
    step_deg = abs(float(np.asarray(grid_knee_deg)[1] - np.asarray(grid_knee_deg)[0]))
    sigma_bins = settings.smoothing_deg / step_deg
    weight = (valid & responds).astype(float)
    num = gaussian_filter1d(raw, sigma_bins, mode="nearest")
    den = gaussian_filter1d(weight, sigma_bins, mode="nearest")
    with np.errstate(divide="ignore", invalid="ignore"):
        smooth = np.where(den > 0.25, num / den, 0.0)
    step = np.clip(smooth, -settings.max_step_N, settings.max_step_N)
    new = np.clip(F + step, lo, hi)
    return AdaptUpdate(new, new - F, err)


# The Q-filter's smoothed weights of the last call: the robustness evaluation's repetitions pass the
# same bins (valid EMG where the planner's sensitivity responds) again and again.
_LAST_WEIGHT: tuple = ()


def _filtered_weight(weight: np.ndarray, sigma_bins: float) -> np.ndarray:
    """``gaussian_filter1d(weight, sigma_bins, axis=-1, mode="nearest")``, reused while the weights
    and sigma are those of the previous call (read only)."""
    global _LAST_WEIGHT
    key = (weight.shape, float(sigma_bins), weight.tobytes())
    last = _LAST_WEIGHT
    if last and last[0] == key:
        return last[1]
    den = gaussian_filter1d(weight, sigma_bins, axis=-1, mode="nearest")
    den.flags.writeable = False
    _LAST_WEIGHT = (key, den)
    return den


def update_profiles(
    actuator_force_N: np.ndarray,
    binned_emg: np.ndarray,
    desired_force_N: np.ndarray,
    sensitivity: np.ndarray,
    grid_knee_deg: np.ndarray,
    *,
    force_limits_low_N: np.ndarray,
    force_limits_high_N: np.ndarray,
    settings: AdaptSettings = AdaptSettings(),
) -> np.ndarray:
    """:func:`update_profile` for R profiles at once (the robustness evaluation's variants x sets).

    Row ``r`` of the result equals, bit for bit, ``update_profile(actuator_force_N[r], binned_emg[r],
    desired_force_N[r], sensitivity[r], grid_knee_deg, force_limits_N=(force_limits_low_N[r],
    force_limits_high_N[r]), settings=settings).actuator_force_N``: the same element-wise operations
    on (R, G) arrays, the same per-row means (a row with missing EMG takes its mean over its valid
    bins alone, as the single-profile law does) and the same Gaussian Q-filter along the last axis.

    Parameters
    ----------
    actuator_force_N, binned_emg, desired_force_N, sensitivity : ndarray, shape (R, G)
        As :func:`update_profile`, one profile per row.
    grid_knee_deg : ndarray, shape (G,)
        The grid every row shares, evenly spaced.
    force_limits_low_N, force_limits_high_N : ndarray, shape (R, G)
        Each row's force limits, N (per bin).
    settings : AdaptSettings
        Shared by every row (``emg_model`` does not enter the law: the caller forms the EMG).

    Returns
    -------
    ndarray, shape (R, G)
        The profiles for the next repetition (a row the law skips is returned unchanged).
    """
    F = np.asarray(actuator_force_N, dtype=float)
    E = np.asarray(binned_emg, dtype=float)
    fd = np.asarray(desired_force_N, dtype=float)
    S = np.asarray(sensitivity, dtype=float)
    grid = np.asarray(grid_knee_deg, dtype=float)
    lo = np.asarray(force_limits_low_N, dtype=float)
    hi = np.asarray(force_limits_high_N, dtype=float)
    if F.ndim != 2 or not (F.shape == E.shape == fd.shape == S.shape == lo.shape == hi.shape) or grid.shape != F.shape[1:]:
        raise IsotonicError("adaptive update: profiles, EMG, desired forces, sensitivities and limits must share one shape (R, G), "
                            "the grid (G,)")
    R, G = F.shape
    if R == 0:
        return F.copy()
    valid = np.isfinite(E)
    n_valid = valid.sum(axis=1)
    frac = n_valid / G
    e_mean = np.empty(R)
    full = n_valid == G
    if full.all() and E.flags.c_contiguous:
        e_mean[:] = E.mean(axis=1)  # the rows E[full] would copy, in the same layout: the same sums
    elif full.any():
        e_mean[full] = E[full].mean(axis=1)
    for r in np.flatnonzero(~full):
        # The single-profile law's mean over the valid bins (same summation, same bits).
        e_mean[r] = float(E[r][valid[r]].mean()) if n_valid[r] else np.nan
    updated = (frac >= settings.min_valid_fraction) & (e_mean > 0)
    fd_mean = fd.mean(axis=1)[:, None]
    shape = fd / fd_mean
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(valid, E / e_mean[:, None] - shape, np.nan)
    err_db = np.sign(err) * np.clip(np.abs(err) - settings.dead_band, 0.0, None)
    responds = np.abs(S) >= settings.min_sensitivity
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = np.where(valid & responds, -settings.gain * err_db * fd_mean / S, 0.0)
    step_deg = abs(float(grid[1] - grid[0]))
    sigma_bins = settings.smoothing_deg / step_deg
    weight = (valid & responds).astype(float)
    num = gaussian_filter1d(raw, sigma_bins, axis=-1, mode="nearest")
    den = _filtered_weight(weight, sigma_bins)
    with np.errstate(divide="ignore", invalid="ignore"):
        smooth = np.where(den > 0.25, num / den, 0.0)
    step = np.clip(smooth, -settings.max_step_N, settings.max_step_N)
    new = np.clip(F + step, lo, hi)
    return np.where(updated[:, None], new, F)


# ----------------------------------------------------------------------------------------------
# The plan's limits and the subject-feasibility clamp


def plan_force_limits_N(set_forces_N, max_pull_N: float, max_push_N: float) -> tuple[float, float]:
    """(lowest, highest) actuator force an adaptive profile may take, N (< 0 pulls).

    The cylinder's capacity (``max_pull_N``, ``max_push_N``, both > 0) and the plan's own largest
    pull and push over all its sets (``set_forces_N``: every set's planned force table, benchmark
    included): an update never applies more than the plan already does somewhere; it can always
    lower the force to zero.
    """
    forces = np.concatenate([np.asarray(f, float).ravel() for f in set_forces_N])
    lo = max(-float(max_pull_N), min(0.0, float(forces.min())))
    hi = min(float(max_push_N), max(0.0, float(forces.max())))
    return lo, hi


#: Largest fraction of the subject's maximal knee moment (extension or flexion) an adaptive
#: profile may demand of the muscles at any angle. Source: the ACSM position stand on resistance
#: training (Ratamess et al. 2009, Med Sci Sports Exerc 41:687) recommends 60-80 % of the one-
#: repetition maximum for novice-to-intermediate trainees and reserves heavier loads for advanced
#: ones; the upper end of that range is the bound, so learning can raise a profile to a hard set
#: but never to a maximal effort.
SAFE_MVC_FRACTION = 0.8


def subject_force_limits_N(model, support, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, device_torque_per_N,
                           planned_force_N, *, fraction: float = SAFE_MVC_FRACTION, strength_scale: float = 1.0):
    """Per-angle actuator force limits from what the subject can do (the subject-feasibility clamp).

    The knee moment the muscles must give under actuator force F is linear in F (eq. 3:
    ``tau_MUSCLE = -(g + B F)`` with the seat rule, :func:`subjects.leg.muscle_torque_demand`); the
    subject's maximal knee-extension (flexion) moment at an angle is, in the planner's model, every
    knee extensor (flexor) at its maximal force, ``sum_i f_max,i |r_knee,i|`` (TABLE I forces,
    TABLE III moment arms: the model the planner plans with, nominal or personalised, never the
    simulated subject's hidden body). The limits keep the demanded knee moment within ``fraction``
    (:data:`SAFE_MVC_FRACTION`) of it in both directions. They never cut into the planned profile:
    the plan was checked feasible by the planner; the clamp bounds what learning ADDS (where the
    plan already demands more, the update may lower the force, never raise it).

    Parameters
    ----------
    model : subjects.model.LegModel
        The planner's model (its moment arms, strengths and segments).
    support : subjects.leg.SeatSupport
        The planner's seat rule.
    hip_flexion_deg, ankle_dorsiflexion_deg : float
        The seated posture, deg.
    knee_flexion_deg : ndarray, shape (G,)
    device_torque_per_N : ndarray, shape (G, 3)
        Hip, knee, ankle torques per newton of cylinder force (TABLE III signs).
    planned_force_N : ndarray, shape (G,)
        The planned profile.
    fraction : float
        In (0, 1].
    strength_scale : float
        Multiplies the model's maximal moments, e.g. a measured MVC over the model's (1: the model's).

    Returns
    -------
    (lo, hi) : ndarray, shape (G,) each
        N; ``-inf`` / ``inf`` where the knee moment does not depend on the force.
    """
    from subjects.leg import gravity_torques, muscle_torque_demand
    from subjects.moment_arms import moment_arms

    if not (0.0 < fraction <= 1.0):
        raise IsotonicError(f"the subject-feasibility fraction must be in (0, 1], got {fraction!r}")
    knee = np.asarray(knee_flexion_deg, float)
    per_N = np.asarray(device_torque_per_N, float)
    planned = np.asarray(planned_force_N, float)
    hip = np.full(knee.shape, float(hip_flexion_deg))
    ankle = np.full(knee.shape, float(ankle_dorsiflexion_deg))
    g = gravity_torques(model, hip, knee, ankle)
    d0 = muscle_torque_demand(g, np.zeros_like(per_N), support)[:, 1]
    slope = muscle_torque_demand(g, per_N, support)[:, 1] - d0  # knee demand per N (TABLE III: + = flexion)
    A = moment_arms(model, hip, knee, ankle, check=False)[:, 1, :]
    fmax = np.asarray(model.f_max_N, float) * float(strength_scale)
    flexion_max = fraction * (np.clip(A, 0.0, None) * fmax).sum(axis=1)
    extension_max = fraction * (np.clip(-A, 0.0, None) * fmax).sum(axis=1)
    # -extension_max <= d0 + slope F <= flexion_max
    lo = np.full(knee.shape, -np.inf)
    hi = np.full(knee.shape, np.inf)
    pos, neg = slope > 1e-12, slope < -1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (-extension_max - d0) / slope
        b = (flexion_max - d0) / slope
    lo[pos], hi[pos] = a[pos], b[pos]
    lo[neg], hi[neg] = b[neg], a[neg]
    return np.minimum(lo, planned), np.maximum(hi, planned)


# ----------------------------------------------------------------------------------------------
# The ``hill`` EMG-to-force assumption


@dataclass(frozen=True)
class NominalHill:
    """A NOMINAL Hill model of the rectus femoris for turning its EMG into a force estimate.

    Generic published values, the same for every person; deliberately NOT the simulated subject's
    body table (``subjects/data/rajagopal2023.*``): the adaptive mode must not see the body it is
    tested against, or the test would not be independent.

    Attributes
    ----------
    optimal_fiber_length_m : float
        Delp et al. (1990, IEEE Trans Biomed Eng 37:757, Table I): rectus femoris 8.4 cm.
    pennation_deg : float
        Delp et al. (1990): 5 deg.
    optimal_knee_flexion_deg : float
        Knee flexion at which the fibres are at their optimal length, the hip as seated. The generic
        assumption that a muscle works at its optimum where its joint moment peaks: the seated
        knee-extension moment peaks at 60-70 deg of flexion (Pincivero et al. 2004, J Biomech
        37:1689; Marginson & Eston 2001, J Sports Sci 19:875): 65 deg. This is the model's least
        certain value (RF is biarticular and the seated hip shortens it); it is not fitted.
    active_fl_width : float
        Width of the Gaussian active force-length curve ``exp(-(l - 1)^2 / width)``: 0.45 (Thelen
        2003, J Biomech Eng 125:70).
    max_velocity_lopt_per_s : float
        Maximal shortening velocity, optimal fibre lengths per second: 10 (Zajac 1989; Thelen 2003).
    fv_shape : float
        Hill's concentric force-velocity curvature A_f: 0.25 (Hill 1938; Thelen 2003).
    """

    optimal_fiber_length_m: float = 0.084
    pennation_deg: float = 5.0
    optimal_knee_flexion_deg: float = 65.0
    active_fl_width: float = 0.45
    max_velocity_lopt_per_s: float = 10.0
    fv_shape: float = 0.25


def hill_force_factor(knee_flexion_deg, knee_velocity_deg_s, rf_knee_moment_arm_m, params: NominalHill = NominalHill()) -> np.ndarray:
    """The nominal Hill model's force per unit activation of the rectus femoris, f_L(l) f_V(v).

    With a rigid tendon, the musculotendon length changes along the knee as ``dL/dtheta = -r_knee``
    (TABLE III knee sign: + = flexor; the RF's r is negative, so flexing lengthens it), and the
    fibre (pennation ``alpha``) as ``dL / cos(alpha)``: normalised length
    ``l = 1 + (L(theta) - L(theta_opt)) / (l_opt cos alpha)``; shortening velocity
    ``v = r_knee * dtheta/dt / cos(alpha)`` (> 0 while the knee extends), normalised by
    ``v_max = max_velocity_lopt_per_s * l_opt``. Active force-length ``exp(-(l-1)^2 / width)``,
    concentric force-velocity ``(1 - v) / (1 + v / A_f)`` (1 while lengthening or still: the
    update only bins the concentric phase). Passive force and the tendon are left out.

    The ``hill`` EMG model of the update takes the binned envelope as the activation and the force
    estimate as envelope x this factor.

    Parameters
    ----------
    knee_flexion_deg : ndarray, shape (G,)
        The grid, evenly spaced (any order).
    knee_velocity_deg_s : ndarray, shape (G,)
        The knee's flexion velocity in each bin (deg/s; < 0 while extending); NaN where unknown.
    rf_knee_moment_arm_m : ndarray, shape (G,)
        The RF's knee moment arm of the planner's model at the seated hip (TABLE III sign), m.
    params : NominalHill

    Returns
    -------
    ndarray, shape (G,)
        In (0, 1]; NaN where the velocity is NaN.
    """
    knee = np.asarray(knee_flexion_deg, float)
    vel = np.asarray(knee_velocity_deg_s, float)
    r = np.asarray(rf_knee_moment_arm_m, float)
    if not (knee.shape == vel.shape == r.shape) or knee.ndim != 1 or knee.size < 2:
        raise IsotonicError("the Hill factor needs knee angles, velocities and moment arms of one shape (G,), G >= 2")
    order = np.argsort(knee)
    x, rs = np.radians(knee[order]), r[order]
    # L(theta) - L(theta_0) by the trapezoidal rule, then referred to the optimal angle.
    L = np.concatenate([[0.0], np.cumsum(0.5 * (-rs[1:] - rs[:-1]) * np.diff(x))])
    L -= np.interp(np.radians(params.optimal_knee_flexion_deg), x, L)
    cos_a = np.cos(np.radians(params.pennation_deg))
    l_norm = np.empty_like(L)
    l_norm[order] = 1.0 + L / (params.optimal_fiber_length_m * cos_a)
    fl = np.exp(-((l_norm - 1.0) ** 2) / params.active_fl_width)
    v_norm = r * np.radians(vel) / cos_a / (params.max_velocity_lopt_per_s * params.optimal_fiber_length_m)
    v = np.clip(v_norm, 0.0, 0.99)
    fv = (1.0 - v) / (1.0 + v / params.fv_shape)
    return np.where(np.isfinite(vel), fl * fv, np.nan)


# ----------------------------------------------------------------------------------------------
# The planner's sensitivity


def nominal_sensitivity(model, support, hip_flexion_deg: float, knee_flexion_deg, ankle_dorsiflexion_deg: float, device_torque_per_N,
                        actuator_force_N, *, muscle: str = "rectus_femoris", step_N: float = 5.0) -> np.ndarray:
    """∂f_target/∂F of the planner's model along a grid (dimensionless): the S of the update law.

    A central difference (± ``step_N``) of the planner's prediction (eq. 3 with the seat rule,
    :func:`subjects.leg.muscle_torque_demand`; static optimisation, :func:`subjects.prediction.predict_forces`)
    about ``actuator_force_N``: the computation of :func:`protocol.planning.predicted_force_N`, with
    the device's torques per newton given (the planner's nominal lever in the session, the device as
    fitted in the robustness evaluation).

    Parameters
    ----------
    model : subjects.model.LegModel
    support : subjects.leg.SeatSupport
    hip_flexion_deg, ankle_dorsiflexion_deg : float
    knee_flexion_deg : ndarray, shape (G,)
    device_torque_per_N : ndarray, shape (G, 3)
    actuator_force_N : ndarray, shape (G,)
    muscle : str
    step_N : float

    Returns
    -------
    ndarray, shape (G,)
        Negative where more pull (F < 0) loads the target more.
    """
    from subjects.leg import gravity_torques, muscle_torque_demand
    from subjects.moment_arms import moment_arms
    from subjects.prediction import predict_forces

    knee = np.asarray(knee_flexion_deg, float)
    hip, ankle = np.full(knee.shape, float(hip_flexion_deg)), np.full(knee.shape, float(ankle_dorsiflexion_deg))
    A = moment_arms(model, hip, knee, ankle, check=False)
    g = gravity_torques(model, hip, knee, ankle)
    per_N = np.asarray(device_torque_per_N, float)
    F = np.asarray(actuator_force_N, float)
    j = model.muscle_index(muscle)

    def target(force):
        return predict_forces(A, muscle_torque_demand(g, per_N * force[:, None], support), model.f_max_N).forces_N[:, j]

    return (target(F + step_N) - target(F - step_N)) / (2.0 * step_N)
