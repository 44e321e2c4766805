"""Voluntary movement of a simulated subject: the sets' knee extensions and the isometric MVC trial.

A set is ``n_reps`` extensions from about 90 deg to about 45 deg of knee flexion, each a
minimum-jerk movement (Flash & Hogan 1985) lightly time-warped, so starts and stops are smooth (zero
velocity and acceleration) and no two repetitions are identical. Between extensions the leg holds
briefly at the top, returns to about 90 deg (eccentric) and pauses. The subject's habits
(:class:`subjects.cohort.MovementHabits`) set pace, end points and their variability; the paper's
instruction, a slow concentric velocity below 45 deg/s (4.1), is built into the ranges: a
minimum-jerk extension of D deg in T s peaks at 1.875 D / T, the warp speeds it up by at most its
amplitude (<= 8 %), and with D <= 51 deg and T >= 2.4 s the peak stays below 43 deg/s.

The movement does not depend on the device force: the model is quasi-static (eq. 3), the device
force sets the muscle demand, not the motion. Hip and ankle stay near the subject's seated angles,
with a small coupling to the knee (the pelvis rolls back as the knee extends) and a slow drift.

Everything is generated per segment with array operations; the only Python loop runs over
repetitions.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from subjects.cohort import Subject
from subjects.noise import colored_noise
from subjects.errors import IsotonicError

DEVICE_RATE_HZ = 200.0

#: Phase codes of :attr:`Movement.phase`.
PHASE_REST = 0
PHASE_CONCENTRIC = 1
PHASE_HOLD = 2
PHASE_ECCENTRIC = 3
PHASE_PAUSE = 4
PHASE_MVC_RAMP = 5
PHASE_MVC_HOLD = 6
PHASE_MVC_RELEASE = 7
PHASE_NAMES = ("rest", "concentric", "hold", "eccentric", "pause", "mvc_ramp", "mvc_hold", "mvc_release")

# Repetition-to-repetition spread (lognormal sigma) of the pause and hold durations: modelling choice.
_PAUSE_CV = 0.2
# Number of cosine modes of the time warp: slow enough (<= 3 half-waves per extension) to look like a
# change of pace, not tremor.
_WARP_MODES = 3
# The knee angle at which hip and ankle coupling are zero, and the excursion they refer to (deg).
_COUPLING_START_DEG = 90.0
_COUPLING_SPAN_DEG = 45.0


@dataclass(frozen=True)
class Movement:
    """A movement sampled at ``fs_hz``; every array has shape (T,).

    Attributes
    ----------
    t_s : time from the start of the movement (s)
    knee_flexion_deg, hip_flexion_deg, ankle_dorsiflexion_deg : joint angles, flexion-positive deg
    knee_velocity_deg_s : d(knee flexion)/dt (negative while extending), deg/s
    phase : int8 phase codes (:data:`PHASE_NAMES`)
    rep_index : 0-based repetition during its concentric phase, -1 elsewhere (the contract's
        ``rep_index``: a repetition spans the 90 -> 45 deg extension)
    cycle_index : repetition a sample belongs to, from its concentric start to the next one's (the hold,
        return and pause included), -1 before the first
    rep_start_idx, rep_end_idx : shape (R,), first sample of each concentric phase and one past its last
    effort : MVC trials only, the voluntary effort 0..1 (None for sets)
    """

    fs_hz: float
    t_s: np.ndarray
    knee_flexion_deg: np.ndarray
    hip_flexion_deg: np.ndarray
    ankle_dorsiflexion_deg: np.ndarray
    knee_velocity_deg_s: np.ndarray
    phase: np.ndarray
    rep_index: np.ndarray
    cycle_index: np.ndarray
    rep_start_idx: np.ndarray
    rep_end_idx: np.ndarray
    effort: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_reps(self) -> int:
        return int(self.rep_start_idx.shape[0])

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.fs_hz


def _min_jerk(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk position and its derivative for normalised time x in [0, 1]."""
    x2 = x * x
    return x2 * x * (10.0 - 15.0 * x + 6.0 * x2), 30.0 * x2 * (1.0 - 2.0 * x + x2)


@functools.lru_cache(maxsize=4)
def _warp_cosines(n_modes: int) -> np.ndarray:
    """``cos(pi m tau)`` of the warp's modes ``m = 1..n_modes`` on the 513-point grid of [0, 1] that
    :func:`set_movement` normalises each warp on, shape (513, n_modes): the same for every
    repetition, so computed once per process (read-only)."""
    fine = np.linspace(0.0, 1.0, 513)
    out = np.cos(np.pi * np.outer(fine, np.arange(1, n_modes + 1)))
    out.flags.writeable = False
    return out


def _truncated(rng: np.random.Generator, loc: np.ndarray | float, scale: float, lo: float, hi: float, n: int, *, log: bool = False) -> np.ndarray:
    """n draws of a normal (or, with ``log``, lognormal around ``loc``) redrawn until inside [lo, hi]."""
    loc = np.broadcast_to(np.asarray(loc, float), (n,))

    def draw(idx: np.ndarray) -> np.ndarray:
        z = rng.standard_normal(idx.size)
        return loc[idx] * np.exp(scale * z) if log else loc[idx] + scale * z

    out = draw(np.arange(n))
    for _ in range(10_000):
        bad = np.flatnonzero((out < lo) | (out > hi))
        if bad.size == 0:
            return out
        out[bad] = draw(bad)
    raise IsotonicError(f"cannot draw inside [{lo}, {hi}] around {loc[0]:g}; check the movement limits")


def _drift(rng: np.random.Generator, n: int, fs_hz: float, sd_deg: float, bandwidth_hz: float) -> np.ndarray:
    """Slow random drift (deg): unit-variance noise with a 2nd-order low-pass power spectrum, times sd."""
    return sd_deg * colored_noise(rng, n, fs_hz, lambda f: 1.0 / (1.0 + (f / bandwidth_hz) ** 4))


def _hip_and_ankle(subject: Subject, rng: np.random.Generator, knee_deg: np.ndarray, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    p = subject.posture
    progress = (_COUPLING_START_DEG - knee_deg) / _COUPLING_SPAN_DEG
    n = knee_deg.shape[0]
    hip = p.hip_flexion_deg - p.hip_coupling_deg * progress + _drift(rng, n, fs_hz, p.hip_drift_sd_deg, p.drift_bandwidth_hz)
    ankle = p.ankle_dorsiflexion_deg + p.ankle_coupling_deg * progress + _drift(rng, n, fs_hz, p.ankle_drift_sd_deg, p.drift_bandwidth_hz)
    return hip, ankle


def set_movement(subject: Subject, rng: np.random.Generator, n_reps: int = 10, *, fs_hz: float = DEVICE_RATE_HZ, lead_in_s: float = 1.0, lead_out_s: float = 1.0) -> Movement:
    """One set of voluntary knee extensions.

    Parameters
    ----------
    subject : Subject
    rng : numpy.random.Generator
        The subject's ``movement`` stream (one call per set, in session order).
    n_reps : int
        Repetitions (the paper: 10).
    fs_hz : float
        Sample rate (the DAQ's 200 Hz).
    lead_in_s, lead_out_s : float
        Rest at the start angle before the first extension and after the last return (s).

    Returns
    -------
    Movement
    """
    if n_reps < 1:
        raise IsotonicError("a set needs at least one repetition")
    if not fs_hz > 0 or lead_in_s < 0 or lead_out_s < 0:
        raise IsotonicError("sample rate must be positive and lead-in/out times non-negative")
    h = subject.movement
    starts = _truncated(rng, 90.0 + h.start_bias_deg, h.endpoint_sd_deg, *h.start_limits_deg, n_reps + 1)
    ends = _truncated(rng, 45.0 + h.end_bias_deg, h.endpoint_sd_deg, *h.end_limits_deg, n_reps)
    conc = _truncated(rng, h.concentric_duration_s, h.duration_cv, *h.rep_duration_limits_s, n_reps, log=True)
    ecc = conc * h.eccentric_ratio * np.exp(h.duration_cv * rng.standard_normal(n_reps))
    hold = h.hold_s * np.exp(_PAUSE_CV * rng.standard_normal(n_reps))
    pause = h.pause_s * np.exp(_PAUSE_CV * rng.standard_normal(n_reps))
    warp = rng.standard_normal((n_reps, _WARP_MODES))

    knee_parts, vel_parts, phase_codes, rep_codes, cycle_codes, lengths = [], [], [], [], [], []
    rep_start, rep_end = [], []
    count = 0

    def add(knee: np.ndarray, vel: np.ndarray, phase: int, rep: int, cycle: int) -> None:
        nonlocal count
        knee_parts.append(knee)
        vel_parts.append(vel)
        # The codes are constant per segment: repeated once at the end (np.repeat), not filled per segment.
        phase_codes.append(phase)
        rep_codes.append(rep)
        cycle_codes.append(cycle)
        lengths.append(knee.shape[0])
        count += knee.shape[0]

    def still(angle: float, duration_s: float, phase: int, cycle: int) -> None:
        n = int(round(duration_s * fs_hz))
        if n > 0:
            add(np.full(n, angle), np.zeros(n), phase, -1, cycle)

    def stroke(a: float, b: float, duration_s: float, phase: int, rep: int, cycle: int, modes: np.ndarray | None) -> None:
        n = max(2, int(round(duration_s * fs_hz)))
        tau = np.arange(n) / n
        if modes is None:
            phi, dphi = tau, np.ones(n)
        else:
            m = np.arange(1, modes.size + 1)
            # Normalise the warp so that the speed departs from minimum jerk by at most warp_amplitude:
            # phi' = 1 + sum b_m cos(m pi tau) > 0 keeps the extension monotone, phi(0)=0, phi(1)=1.
            shape = _warp_cosines(modes.size) @ modes
            coef = modes * (h.warp_amplitude / np.abs(shape).max())
            arg = np.pi * np.outer(tau, m)  # once for the sines and the cosines
            phi = tau + (np.sin(arg) / (np.pi * m)) @ coef
            dphi = 1.0 + np.cos(arg) @ coef
        pos, dpos = _min_jerk(phi)
        span = b - a
        add(a + span * pos, span * (fs_hz / n) * dpos * dphi, phase, rep, cycle)

    still(starts[0], lead_in_s, PHASE_REST, -1)
    for k in range(n_reps):
        rep_start.append(count)
        stroke(starts[k], ends[k], conc[k], PHASE_CONCENTRIC, k, k, warp[k])
        rep_end.append(count)
        still(ends[k], hold[k], PHASE_HOLD, k)
        stroke(ends[k], starts[k + 1], ecc[k], PHASE_ECCENTRIC, -1, k, None)
        if k < n_reps - 1:
            still(starts[k + 1], pause[k], PHASE_PAUSE, k)
    still(starts[n_reps], lead_out_s, PHASE_REST, n_reps - 1)
    # Close the last return exactly on its end angle (one sample), so the set ends at rest.
    add(np.array([starts[n_reps]]), np.zeros(1), PHASE_REST, -1, n_reps - 1)

    knee = np.concatenate(knee_parts)
    hip, ankle = _hip_and_ankle(subject, rng, knee, fs_hz)
    p = subject.posture
    if p.hip_rep_sd_deg > 0 or p.ankle_rep_sd_deg > 0:
        # Each repetition's own hip and ankle offset, placed at its concentric start and linear in
        # time in between (cohort.toml [variability]); drawn last so the rest of the set keeps its numbers.
        offsets = rng.standard_normal((2, n_reps))
        at = np.asarray(rep_start, float)
        t = np.arange(knee.shape[0], dtype=float)
        hip = hip + p.hip_rep_sd_deg * np.interp(t, at, offsets[0])
        ankle = ankle + p.ankle_rep_sd_deg * np.interp(t, at, offsets[1])
    return Movement(
        fs_hz=float(fs_hz),
        t_s=np.arange(knee.shape[0]) / fs_hz,
        knee_flexion_deg=knee,
        hip_flexion_deg=hip,
        ankle_dorsiflexion_deg=ankle,
        knee_velocity_deg_s=np.concatenate(vel_parts),
        phase=np.repeat(np.array(phase_codes, np.int8), lengths),
        rep_index=np.repeat(np.array(rep_codes, np.int32), lengths),
        cycle_index=np.repeat(np.array(cycle_codes, np.int32), lengths),
        rep_start_idx=np.array(rep_start, np.int64),
        rep_end_idx=np.array(rep_end, np.int64),
    )


def mvc_movement(subject: Subject, rng: np.random.Generator, *, fs_hz: float = DEVICE_RATE_HZ) -> Movement:
    """The isometric MVC trial: knee held at the protocol's angle, effort rest -> ramp -> hold -> release.

    The ramp and release are minimum-jerk in effort (a smooth build-up to maximal effort, as
    MVC instructions ask). Hip and ankle drift as in a set. ``effort`` is 0..1; the activation it
    produces is ``effort * subject.emg.mvc_activation`` (the voluntary activation the subject reaches).
    """
    m = subject.mvc
    counts = [int(round(d * fs_hz)) for d in (m.rest_before_s, m.ramp_s, m.hold_s, m.release_s, m.rest_after_s)]
    ramp_pos, _ = _min_jerk(np.arange(counts[1]) / max(counts[1], 1))
    rel_pos, _ = _min_jerk(np.arange(counts[3]) / max(counts[3], 1))
    effort = np.concatenate([np.zeros(counts[0]), ramp_pos, np.ones(counts[2]), 1.0 - rel_pos, np.zeros(counts[4])])
    phase = np.concatenate(
        [np.full(c, p, np.int8) for c, p in zip(counts, (PHASE_REST, PHASE_MVC_RAMP, PHASE_MVC_HOLD, PHASE_MVC_RELEASE, PHASE_REST))]
    )
    n = effort.shape[0]
    knee = np.full(n, m.knee_flexion_deg)
    hip, ankle = _hip_and_ankle(subject, rng, knee, fs_hz)
    return Movement(
        fs_hz=float(fs_hz),
        t_s=np.arange(n) / fs_hz,
        knee_flexion_deg=knee,
        hip_flexion_deg=hip,
        ankle_dorsiflexion_deg=ankle,
        knee_velocity_deg_s=np.zeros(n),
        phase=phase,
        rep_index=np.full(n, -1, np.int32),
        cycle_index=np.full(n, -1, np.int32),
        rep_start_idx=np.zeros(0, np.int64),
        rep_end_idx=np.zeros(0, np.int64),
        effort=effort,
    )
