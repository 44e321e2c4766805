"""Muscle fatigue and recovery: the three-compartment controller model (3CC-r).

Xia & Frey-Law (2008, J Biomech 41:3046) split each muscle's motor-unit pool into fractions that sum
to one: active ``M_A``, fatigued ``M_F`` and resting ``M_R``. A controller recruits resting units to
meet a target load ``TL`` (fraction of the fresh maximum force):

    dM_A/dt = C(t) - F M_A
    dM_F/dt = F M_A - R_eff M_F
    dM_R/dt = R_eff M_F - C(t)

    C = L_D (TL - M_A)   if M_A < TL and M_R > TL - M_A
    C = L_D M_R          if M_A < TL and M_R <= TL - M_A      (not enough resting units left)
    C = L_R (TL - M_A)   if M_A >= TL

``R_eff = R`` while working and ``r R`` at rest (``TL`` below a small threshold): the rest-recovery
multiplier of Looft, Herkert & Frey-Law (2018, J Biomech 77:16). Joint-specific ``F`` and ``R`` are
those of Frey-Law, Looft & Heitsman (2012, J Biomech 45:1803); the values and their sources are in
``subjects/data/cohort.toml`` ``[fatigue]``.

How capacity maps into force and EMG
------------------------------------
The residual capacity ``M_A + M_R = 1 - M_F`` is the fraction of its fresh maximum force a muscle can
still produce: ``f_max_available = capacity * f_MAX``. The subject's static optimisation uses the
available maxima (:mod:`subjects.response`), and to hold a force ``f`` with fewer usable units the
neural drive must rise: ``activation = f / (f_MAX * capacity)``. The EMG follows the activation
(:mod:`subjects.emg`), so a fatigued subject shows more EMG for the same force; the target load that
drives fatigue is the force relative to the *fresh* maximum, ``TL = f / f_MAX``.

The time constants are tens of seconds (1/F ~ 67 s at the knee), so the model runs on a coarse grid
(default 0.1 s): one Python step per grid point, vectorised over the muscles; a rest of any length is
closed form (:func:`rest`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from subjects.errors import IsotonicError
from subjects.interpolation import interp_columns

DEFAULT_DT_S = 0.1


@dataclass(frozen=True)
class FatigueParameters:
    """Per-muscle rates of the 3CC-r model.

    Attributes
    ----------
    fatigue_rate_per_s, recovery_rate_per_s : tuple of float, length n_muscles
        ``F`` and ``R`` (1/s), TABLE I muscle order.
    rest_recovery_multiplier : float
        ``r``: recovery is ``r`` times faster at rest.
    develop_gain_per_s, relax_gain_per_s : float
        Controller gains ``L_D`` and ``L_R`` (1/s).
    rest_threshold : float
        Target load (fraction of fresh f_MAX) below which a muscle counts as resting.
    low_load_threshold : float or None
        If set, recovery is graded instead of switched: ``R_eff = R (1 + (r - 1) max(0, 1 - TL /
        low_load_threshold))``, full rest recovery at no load falling linearly to the working rate at
        this load, so the low-load phase of each repetition recovers (``subjects/data/bodies.toml``).
        None keeps the switch at ``rest_threshold``.
    """

    fatigue_rate_per_s: tuple[float, ...]
    recovery_rate_per_s: tuple[float, ...]
    rest_recovery_multiplier: float = 15.0
    develop_gain_per_s: float = 10.0
    relax_gain_per_s: float = 10.0
    rest_threshold: float = 0.01
    low_load_threshold: float | None = None

    @property
    def F(self) -> np.ndarray:
        """Fatigue rates, shape (n_muscles,), 1/s."""
        return np.asarray(self.fatigue_rate_per_s, float)

    @property
    def R(self) -> np.ndarray:
        """Recovery rates while working, shape (n_muscles,), 1/s."""
        return np.asarray(self.recovery_rate_per_s, float)


@dataclass(frozen=True)
class FatigueState:
    """Compartment fractions of each muscle's motor-unit pool (each shape (n_muscles,), in [0, 1]).

    ``resting = 1 - active - fatigued``.
    """

    active: np.ndarray
    fatigued: np.ndarray

    @classmethod
    def fresh(cls, n_muscles: int = 9) -> "FatigueState":
        """A rested subject: every unit resting."""
        return cls(active=np.zeros(n_muscles), fatigued=np.zeros(n_muscles))

    @property
    def resting(self) -> np.ndarray:
        return 1.0 - self.active - self.fatigued

    @property
    def capacity(self) -> np.ndarray:
        """Residual capacity ``M_A + M_R``: fraction of the fresh f_MAX available, shape (n_muscles,)."""
        return 1.0 - self.fatigued

    def to_dict(self) -> dict:
        return {"active": self.active.tolist(), "fatigued": self.fatigued.tolist()}


def simulate(params: FatigueParameters, state: FatigueState, target_load: np.ndarray, dt_s: float = DEFAULT_DT_S) -> tuple[np.ndarray, FatigueState]:
    """Integrate the 3CC-r model over a target-load history on a coarse grid.

    Parameters
    ----------
    params : FatigueParameters
    state : FatigueState
        State at the start of the first step.
    target_load : ndarray, shape (K, n_muscles)
        Target load per step (fraction of fresh f_MAX; clipped to [0, 1]).
    dt_s : float
        Step (s). The controller part is integrated exactly for a step (exponential Euler: the active
        pool relaxes towards TL with gain L), so any step is stable; the F and R flows are explicit
        Euler, accurate while ``F dt``, ``r R dt`` << 1 (0.1 s: < 0.003).

    Returns
    -------
    capacity : ndarray, shape (K, n_muscles)
        Residual capacity ``1 - M_F`` at the *start* of each step (what the muscle can give during it).
    final : FatigueState
        State after the last step.
    """
    tl = np.clip(np.asarray(target_load, float), 0.0, 1.0)
    if tl.ndim != 2 or tl.shape[1] != state.active.shape[0]:
        raise IsotonicError(f"target_load must have shape (K, {state.active.shape[0]}), got {tl.shape}")
    if not dt_s > 0:
        raise IsotonicError("the fatigue step dt_s must be positive")
    F, R = params.F, params.R
    R_rest = R * params.rest_recovery_multiplier
    # Fraction of the gap to the target closed in one step by a first-order controller of gain L.
    close_d = 1.0 - np.exp(-params.develop_gain_per_s * dt_s)
    close_r = 1.0 - np.exp(-params.relax_gain_per_s * dt_s)
    ma = state.active.astype(float).copy()
    mf = state.fatigued.astype(float).copy()
    capacity = np.empty_like(tl)
    graded = params.low_load_threshold is not None
    _simulate_kernel(tl, F, R, R_rest, close_d, close_r, dt_s, params.rest_threshold,
                     params.low_load_threshold if graded else 1.0, graded, ma, mf, capacity)
    return capacity, FatigueState(active=ma, fatigued=mf)


@njit(cache=True)
def _simulate_kernel(tl, F, R, R_rest, close_d, close_r, dt_s, rest_threshold, low_load, graded, ma, mf, capacity):
    """The 3CC-r steps of :func:`simulate`, compiled (one step per coarse grid point, per muscle)."""
    for k in range(tl.shape[0]):
        for i in range(tl.shape[1]):
            capacity[k, i] = 1.0 - mf[i]
            target = tl[k, i]
            mr = 1.0 - ma[i] - mf[i]
            gap = target - ma[i]
            # Recruitment (gap > 0) is limited by the resting pool; derecruitment (gap < 0) is not.
            recruit = min(close_d * gap, mr) if gap > 0 else close_r * gap
            fatigue_flow = F[i] * ma[i] * dt_s
            if graded:
                R_eff = R[i] + (R_rest[i] - R[i]) * min(max(1.0 - target / low_load, 0.0), 1.0)
            else:
                R_eff = R_rest[i] if target < rest_threshold else R[i]
            recovery_flow = R_eff * mf[i] * dt_s
            ma[i] = min(max(ma[i] + recruit - fatigue_flow, 0.0), 1.0)
            mf[i] = min(max(mf[i] + fatigue_flow - recovery_flow, 0.0), 1.0 - ma[i])


def rest(params: FatigueParameters, state: FatigueState, duration_s: float) -> FatigueState:
    """The state after resting (target load 0) for ``duration_s`` seconds, in closed form.

    With TL = 0 the controller derecruits, ``C = -L_R M_A``, and the model is linear:

        M_A(t) = M_A0 exp(-k t),                      k = L_R + F
        M_F(t) = M_F0 exp(-r R t) + F M_A0 (exp(-r R t) - exp(-k t)) / (k - r R)
    """
    if duration_s < 0:
        raise IsotonicError("a rest cannot last a negative time")
    t = float(duration_s)
    F = params.F
    Rr = params.R * params.rest_recovery_multiplier
    k = params.relax_gain_per_s + F
    ma0, mf0 = state.active.astype(float), state.fatigued.astype(float)
    decay_a = np.exp(-k * t)
    decay_f = np.exp(-Rr * t)
    ma = ma0 * decay_a
    mf = mf0 * decay_f + F * ma0 * (decay_f - decay_a) / (k - Rr)
    return FatigueState(active=ma, fatigued=np.clip(mf, 0.0, 1.0 - ma))


def block_target_load(forces_N: np.ndarray, f_max_fresh_N: np.ndarray, fs_hz: float, dt_s: float = DEFAULT_DT_S) -> np.ndarray:
    """Average target load per coarse step from forces sampled at ``fs_hz``.

    Parameters
    ----------
    forces_N : ndarray, shape (T, n_muscles)
    f_max_fresh_N : ndarray, shape (n_muscles,)
        Fresh maximum forces (TL is relative to these).
    fs_hz, dt_s : float
        Sample rate and coarse step; the last, partial block is averaged over what it holds.

    Returns
    -------
    ndarray, shape (ceil(T / (fs dt)), n_muscles)
    """
    forces = np.asarray(forces_N, float)
    per = max(1, int(round(fs_hz * dt_s)))
    n = forces.shape[0]
    k = -(-n // per)
    pad = k * per - n
    tl = forces / np.asarray(f_max_fresh_N, float)
    if pad:
        tl = np.concatenate([tl, np.repeat(tl[-1:], pad, axis=0)])
    return tl.reshape(k, per, -1).mean(axis=1)


def capacity_at_samples(capacity_steps: np.ndarray, n_samples: int, fs_hz: float, dt_s: float = DEFAULT_DT_S) -> np.ndarray:
    """Coarse capacity (K, n) -> per-sample capacity (n_samples, n), linear between step starts."""
    cap = np.asarray(capacity_steps, float)
    t_steps = np.arange(cap.shape[0]) * dt_s
    t = np.arange(n_samples) / fs_hz
    if cap.ndim != 2 or cap.shape[0] == 0:  # refused as before (np.interp needs a knot)
        return np.stack([np.interp(t, t_steps, cap[:, i]) for i in range(cap.shape[1])], axis=1)
    # Every compartment's np.interp in one pass (one segment search for all, the same numbers).
    out = np.empty((n_samples, cap.shape[1]))
    interp_columns(t, t_steps, np.ascontiguousarray(cap), out)
    return out
