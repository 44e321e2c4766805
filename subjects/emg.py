"""Synthetic raw surface EMG of the rectus femoris.

Model (per sample n at the EMG rate)::

    emg[n] = gain * ( e(a_RF(t_n + d)) * c_RF[n] + x * e(a_VI(t_n + d)) * c_VI[n] ) + b * w[n]

* ``c_RF``, ``c_VI``: independent, unit-variance Gaussian carriers with the Shwedyk et al. (1977)
  spectrum ``PSD(f) ~ f_h^4 f^2 / ((f^2 + f_l^2)(f^2 + f_h^2)^2)`` (subject-specific ``f_l``, ``f_h``); the
  vastus carrier, seen through more tissue, has its spectrum compressed by ``crosstalk_spectral_scale``.
  Shaping is done on white noise in the frequency domain (one real FFT each way), so the spectrum is
  exact and there is no per-sample loop.
* ``e(a) = a (1 + beta a^2) / (1 + beta)``: the EMG-amplitude-force relation, linear for beta = 0,
  nearly linear at low and moderate activation and curving upward near maximal effort for beta > 0
  (Lawrence & De Luca 1983; Alkner et al. 2000 for the quadriceps). ``e(1) = 1``, so ``gain`` is the
  RMS of the RF's own signal at full activation.
* ``a`` is the activation at the device rate (200 Hz), linearly interpolated to the EMG rate and read
  ``d`` seconds ahead: the electromechanical delay (EMG precedes force; Cavanagh & Komi 1979).
* ``x``: crosstalk fraction from the vasti; ``b``: baseline (amplifier + electrode) noise RMS, white.

Signal-dependent variability is not added by hand: the carrier is Gaussian with an SD that follows
activation, so the rectified EMG's mean and spread both grow in proportion to the level (the
rectified mean of a Gaussian is sqrt(2/pi) of its SD), which is the signal-dependent noise of
Harris & Wolpert (1998).

Parameters and their sources: ``subjects/data/cohort.toml`` ``[emg]``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from subjects.cohort import Subject
from subjects.errors import IsotonicError
from subjects.interpolation import between
from subjects.noise import colored_noise, noise_length, shaped_noise, shaping_gain

if TYPE_CHECKING:  # only the type is needed here (mvc_trial imports movement where it runs)
    from subjects.movement import Movement

DEFAULT_EMG_RATE_HZ = 2000.0
AMPLIFIER_RATE_HZ = 8000.0  # the paper's Myopac Jr. analog output


@dataclass(frozen=True)
class EmgSignal:
    """A raw EMG record: ``samples_V`` (N,) at ``fs_hz`` starting at ``t0_s`` (s)."""

    t0_s: float
    fs_hz: float
    samples_V: np.ndarray

    @property
    def t_s(self) -> np.ndarray:
        """Sample times, shape (N,), s."""
        return self.t0_s + np.arange(self.samples_V.shape[0]) / self.fs_hz

    @property
    def n_samples(self) -> int:
        return int(self.samples_V.shape[0])


def shwedyk_psd(f_hz: np.ndarray, f_low_hz: float, f_high_hz: float) -> np.ndarray:
    """Shwedyk et al. (1977) surface-EMG spectrum shape, ``f_h^4 f^2 / ((f^2 + f_l^2)(f^2 + f_h^2)^2)``."""
    f2 = np.asarray(f_hz, float) ** 2
    return f_high_hz**4 * f2 / ((f2 + f_low_hz**2) * (f2 + f_high_hz**2) ** 2)


def shwedyk_median_frequency_hz(f_low_hz: float, f_high_hz: float, fs_hz: float = DEFAULT_EMG_RATE_HZ) -> float:
    """Median frequency of the Shwedyk spectrum band-limited to the Nyquist frequency (numerical)."""
    f = np.linspace(0.0, fs_hz / 2.0, 200_001)
    c = np.cumsum(shwedyk_psd(f, f_low_hz, f_high_hz))
    return float(f[np.searchsorted(c, c[-1] / 2.0)])


def amplitude_of_activation(activation: np.ndarray, nonlinearity: float) -> np.ndarray:
    """EMG amplitude (fraction of the full-activation RMS) for activation 0..1 (clipped): ``a(1+b a^2)/(1+b)``."""
    a = np.clip(np.asarray(activation, float), 0.0, 1.0)
    return a * (1.0 + nonlinearity * a * a) / (1.0 + nonlinearity)


def _upsample(values: np.ndarray, in_fs_hz: float, n_out: int, out_fs_hz: float, lead_s: float) -> np.ndarray:
    t_in = np.arange(values.shape[0]) / in_fs_hz
    t_out = np.arange(n_out) / out_fs_hz + lead_s
    return np.interp(t_out, t_in, values)


@njit(cache=True)
def _amplitude_at(u, nonlinearity, denominator):
    """``amplitude_of_activation`` of one value (np.clip's rule: NaN kept, a bound kept, -0.0 too)."""
    if not np.isnan(u):
        u = u if u >= 0.0 else 0.0
        u = u if u <= 1.0 else 1.0
    return u * (1.0 + nonlinearity * u * u) / denominator


@njit(cache=True)
def _interp_amplitude(t_out, t_in, values, nonlinearity, out):
    """``amplitude_of_activation(np.interp(t_out, t_in, values), nonlinearity)`` in one pass, the
    same numbers: numpy's interpolation rule (slope of the segment, the knot's value where a time
    falls on a knot, the end values outside) for increasing ``t_out`` and ``t_in``, and np.clip's
    rule (NaN kept; a value equal to a bound kept, -0.0 too)."""
    last = t_in.shape[0] - 1
    denominator = 1.0 + nonlinearity
    j = 0
    for k in range(t_out.shape[0]):
        x = t_out[k]
        if np.isnan(x):
            u = x
        elif x < t_in[0]:
            u = values[0]
        elif x > t_in[last]:
            u = values[last]
        else:
            while j < last and t_in[j + 1] <= x:
                j += 1
            u = values[j] if j == last or t_in[j] == x else between(values[j], values[j + 1], t_in[j], t_in[j + 1], x)
        out[k] = _amplitude_at(u, nonlinearity, denominator)


@njit(cache=True)
def _mix(t_in, a_rf, a_vi, lead_s, fs_hz, nonlinearity, c_rf, c_vi, crosstalk, gain, skin_expm1, skin_change, baseline,
         baseline_rms, out):
    """The raw EMG sample by sample, in one pass, the numbers of the array expressions it replaces::

        env = amplitude_of_activation(np.interp(arange(n) / fs_hz + lead_s, t_in, a), nonlinearity)
        out = env_rf * c_rf;  out += (crosstalk * env_vi) * c_vi;  out *= gain
        out *= 1.0 + skin_change * -skin_expm1      (where skin_expm1 has n values; else skipped)
        out += baseline_rms * baseline

    The interpolation is :func:`_interp_amplitude`'s, one segment search for both activations
    (they share their clocks)."""
    denominator = 1.0 + nonlinearity
    skin = skin_expm1.shape[0] == out.shape[0]
    last = t_in.shape[0] - 1
    j = 0
    for k in range(out.shape[0]):
        x = k / fs_hz + lead_s
        if np.isnan(x):
            u_rf = x
            u_vi = x
        elif x < t_in[0]:
            u_rf = a_rf[0]
            u_vi = a_vi[0]
        elif x > t_in[last]:
            u_rf = a_rf[last]
            u_vi = a_vi[last]
        else:
            while j < last and t_in[j + 1] <= x:
                j += 1
            if j == last or t_in[j] == x:
                u_rf = a_rf[j]
                u_vi = a_vi[j]
            else:
                u_rf = between(a_rf[j], a_rf[j + 1], t_in[j], t_in[j + 1], x)
                u_vi = between(a_vi[j], a_vi[j + 1], t_in[j], t_in[j + 1], x)
        v = _amplitude_at(u_rf, nonlinearity, denominator) * c_rf[k]
        v = v + (crosstalk * _amplitude_at(u_vi, nonlinearity, denominator)) * c_vi[k]
        v = v * gain
        if skin:
            v = v * (1.0 + skin_change * -skin_expm1[k])
        out[k] = v + baseline_rms * baseline[k]


@njit(cache=True)
def _skin_exponent(fs_hz, t0_s, settle_s, out):
    """``-(np.arange(n) / fs_hz + t0_s) / settle_s`` in one pass, the same operations in their
    order (four array passes before)."""
    for k in range(out.shape[0]):
        out[k] = -(k / fs_hz + t0_s) / settle_s


@functools.lru_cache(maxsize=8)
def _carrier_gain(m: int, fs_hz: float, f_low_hz: float, f_high_hz: float) -> np.ndarray:
    """The Shwedyk shaping gain of a carrier (:func:`subjects.noise.shaping_gain`), once per length,
    rate and corner frequencies: a subject's sets share their FFT length. Read-only."""
    gain = shaping_gain(m, fs_hz, lambda f: shwedyk_psd(f, f_low_hz, f_high_hz))
    gain.flags.writeable = False
    return gain


def synthesize_emg(
    subject: Subject,
    rng: np.random.Generator,
    rf_activation: np.ndarray,
    vasti_activation: np.ndarray,
    *,
    activation_fs_hz: float = 200.0,
    fs_hz: float = DEFAULT_EMG_RATE_HZ,
    t0_s: float = 0.0,
) -> EmgSignal:
    """Raw RF surface EMG for an activation history.

    Parameters
    ----------
    subject : Subject
    rng : numpy.random.Generator
        The subject's ``emg`` stream (or ``mvc`` for the MVC trial); one call per recorded segment.
    rf_activation, vasti_activation : ndarray, shape (T,)
        Activations (force / available maximum, 0..1) at ``activation_fs_hz``; sample k is at
        ``t0_s + k / activation_fs_hz``.
    activation_fs_hz : float
        Rate of the activations (the device's 200 Hz).
    fs_hz : float
        EMG rate: 2000 Hz (default, the real recording's) or 8000 Hz (the paper's amplifier).
    t0_s : float
        Time of the first sample (s), carried into the result.

    Returns
    -------
    EmgSignal
        ``round(T * fs_hz / activation_fs_hz)`` samples, volts.
    """
    a_rf = np.asarray(rf_activation, float)
    a_vi = np.asarray(vasti_activation, float)
    if a_rf.ndim != 1 or a_rf.shape != a_vi.shape:
        raise IsotonicError("RF and vasti activations must be 1-D arrays of the same length")
    if not (fs_hz > 0 and activation_fs_hz > 0):
        raise IsotonicError("sample rates must be positive")
    if fs_hz < 2.0 * 450.0:
        raise IsotonicError(f"an EMG rate of {fs_hz:g} Hz aliases surface EMG; use at least 900 Hz (2000 or 8000)")
    e = subject.emg
    n = int(round(a_rf.shape[0] * fs_hz / activation_fs_hz))
    if n == 0:
        return EmgSignal(t0_s=float(t0_s), fs_hz=float(fs_hz), samples_V=np.zeros(0))
    # Fixed draw order (RF carrier, vastus carrier, baseline) so a seed gives the same bytes:
    # colored_noise's draws and numbers, with each carrier's gain computed once per length.
    m = noise_length(n)
    s = e.crosstalk_spectral_scale
    c_rf = shaped_noise(rng, n, _carrier_gain(m, float(fs_hz), float(e.f_low_hz), float(e.f_high_hz)))
    c_vi = shaped_noise(rng, n, _carrier_gain(m, float(fs_hz), float(e.f_low_hz * s), float(e.f_high_hz * s)))
    baseline = rng.standard_normal(n)
    if e.skin_gain_change:
        # Electrode-skin change over the session (cohort.toml [variability.skin_gain_change]):
        # 1 - skin_gain_change * expm1(-(t0 + t) / skin_settle_s), numpy's expm1 (as before) of the
        # exponent _skin_exponent writes in one pass.
        skin = np.empty(n)
        _skin_exponent(float(fs_hz), float(t0_s), float(e.skin_settle_s), skin)
        np.expm1(skin, out=skin)
    else:
        skin = np.zeros(0)
    out = np.empty(n)
    _mix(np.arange(a_rf.shape[0]) / activation_fs_hz, np.ascontiguousarray(a_rf), np.ascontiguousarray(a_vi), float(e.delay_s), float(fs_hz),
         float(e.nonlinearity), c_rf, c_vi, float(e.crosstalk_fraction), float(e.gain), skin, float(e.skin_gain_change), baseline,
         float(e.baseline_rms_V), out)
    return EmgSignal(t0_s=float(t0_s), fs_hz=float(fs_hz), samples_V=out)


@dataclass(frozen=True)
class MvcTrial:
    """The MVC recording of one subject.

    ``movement`` is the isometric trial at the device rate (its ``effort`` 0..1); ``rf_activation`` and
    ``vasti_activation`` (T,) are the neural drives (effort x the subject's voluntary activation);
    ``rf_force_N`` and ``vasti_force_N`` (T,) what they produce with the given capacity; ``emg`` the
    raw record.
    """

    movement: "Movement"
    rf_activation: np.ndarray
    vasti_activation: np.ndarray
    rf_force_N: np.ndarray
    vasti_force_N: np.ndarray
    emg: EmgSignal
    #: The knee-extension torque (N m, > 0 extends) the leg exerts on the locked device, (T,): the
    #: muscles' knee moment less the leg's weight moment (what the device's force sensor measures);
    #: None where a trial does not compute it.
    device_knee_torque_Nm: np.ndarray | None = None


def mvc_trial(subject: Subject, rng: np.random.Generator, fs_hz: float = DEFAULT_EMG_RATE_HZ, *, capacity: np.ndarray | None = None, t0_s: float = 0.0) -> MvcTrial:
    """The isometric MVC trial used to normalise the EMG, as the paper does (4.1).

    The knee extensors are driven to ``effort * mvc_activation``; the force they produce is that
    activation times the available maximum ``capacity * f_MAX`` (fresh: capacity 1).

    Parameters
    ----------
    subject : Subject
    rng : numpy.random.Generator
        The subject's ``mvc`` stream (movement drift first, then the EMG).
    fs_hz : float
        EMG rate (2000 or 8000 Hz).
    capacity : ndarray, shape (9,), optional
        Fatigue capacity per muscle at the time of the trial (default fresh).
    t0_s : float
        Session time of the trial's first sample.
    """
    from subjects.movement import DEVICE_RATE_HZ, mvc_movement

    mov = mvc_movement(subject, rng, fs_hz=DEVICE_RATE_HZ)
    drive = mov.effort * subject.emg.mvc_activation
    model = subject.model
    rf, vi = model.muscle_index("rectus_femoris"), model.muscle_index("vastus_intermedius")
    cap = np.ones(len(model.muscles)) if capacity is None else np.asarray(capacity, float)
    emg = synthesize_emg(subject, rng, drive, drive, activation_fs_hz=DEVICE_RATE_HZ, fs_hz=fs_hz, t0_s=t0_s)
    return MvcTrial(
        movement=mov,
        rf_activation=drive,
        vasti_activation=drive.copy(),
        rf_force_N=drive * cap[rf] * model.f_max_N[rf],
        vasti_force_N=drive * cap[vi] * model.f_max_N[vi],
        emg=emg,
    )
