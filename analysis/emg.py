"""Surface-EMG linear envelope: band-pass, full-wave rectify, 2 Hz low-pass, normalise to MVC.

The paper (section 4.1) says the EMG was "filtered by a Butterworth low-pass filter with a cut-off
frequency of 2Hz and rectified". Read literally (low-pass, then rectify) that removes the EMG, whose
power lies almost entirely above 20 Hz (``paper/model-notes.md``, "EMG processing order"). What the
analysis means, and what this module computes, is the standard linear envelope::

    raw (V) -> band-pass 20-450 Hz -> |.| -> low-pass 2 Hz -> / MVC reference -> resample to 200 Hz

Every filter is a Butterworth in second-order sections applied forward and backward
(``scipy.signal.sosfiltfilt``): zero phase, so the envelope is not delayed against the knee angle it
is binned by, and numerically stable at 2 Hz / 8 kHz where the (b, a) form is not.

All functions take and return NumPy arrays; time runs along the last axis.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
from scipy import signal

from subjects.errors import IsotonicError

__all__ = [
    "EnvelopeParams",
    "bandpass",
    "rectify",
    "lowpass",
    "linear_envelope",
    "linear_envelopes",
    "contiguous_runs",
    "stream_envelope",
    "mvc_reference",
    "normalise",
    "resample_to_clock",
    "resample_channels_to_clock",
]


@dataclass(frozen=True)
class EnvelopeParams:
    """Parameters of the linear envelope and of the MVC reference.

    Attributes
    ----------
    band_low_hz, band_high_hz : float
        Band-pass edges, Hz. The lower edge removes motion artefact and electrode drift; the upper
        one removes noise above the surface-EMG band. The upper edge is clipped to
        ``max_nyquist_fraction`` of the Nyquist frequency at low sampling rates.
    band_order : int
        Butterworth order of the band-pass prototype (the band-pass itself has twice this order).
    lowpass_hz : float
        Cut-off of the envelope low-pass, Hz (the paper's 2 Hz).
    lowpass_order : int
        Butterworth order of the low-pass.
    max_nyquist_fraction : float
        Largest allowed upper band edge as a fraction of Nyquist (a Butterworth edge at Nyquist is
        degenerate).
    mvc_window_s : float
        Length of the window, s, whose mean envelope is the MVC reference (see `mvc_reference`).
    clip_negative : bool
        Set envelope samples below zero to zero. A zero-phase Butterworth low-pass rings after a
        burst (its impulse response has negative lobes), so where a burst is followed by near
        silence the envelope can dip a few percent of the burst's peak below zero. An amplitude
        cannot be negative; on the real recording in ``shared/data/real-emg`` clipping changes the
        mean envelope by at most 0.3 %.

    Notes
    -----
    Forward-backward filtering squares the magnitude response: each cut-off is the -6 dB point of
    the applied filter (-3 dB of one pass), and the roll-off is twice the nominal order.
    """

    band_low_hz: float = 20.0
    band_high_hz: float = 450.0
    band_order: int = 4
    lowpass_hz: float = 2.0
    lowpass_order: int = 4
    max_nyquist_fraction: float = 0.9
    mvc_window_s: float = 1.0
    clip_negative: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.band_low_hz < self.band_high_hz:
            raise IsotonicError(
                f"EMG band-pass edges must satisfy 0 < low < high, got {self.band_low_hz} and {self.band_high_hz} Hz"
            )
        if not 0 < self.lowpass_hz:
            raise IsotonicError(f"EMG envelope low-pass cut-off must be positive, got {self.lowpass_hz} Hz")
        if self.band_order < 1 or self.lowpass_order < 1:
            raise IsotonicError("EMG filter orders must be at least 1")
        if not 0 < self.max_nyquist_fraction < 1:
            raise IsotonicError("max_nyquist_fraction must lie strictly between 0 and 1")
        if not self.mvc_window_s > 0:
            raise IsotonicError(f"MVC window must be positive, got {self.mvc_window_s} s")

    def band_hz(self, fs_hz: float) -> tuple[float, float]:
        """Band-pass edges actually used at sampling rate `fs_hz` (upper edge clipped below Nyquist).

        Raises
        ------
        IsotonicError
            If the clipped upper edge falls to or below the lower edge, or the low-pass cut-off is
            not below Nyquist.
        """
        nyquist = fs_hz / 2.0
        high = min(self.band_high_hz, self.max_nyquist_fraction * nyquist)
        if high <= self.band_low_hz:
            raise IsotonicError(
                f"EMG sampled at {fs_hz:g} Hz has no usable band above {self.band_low_hz:g} Hz; "
                "record the raw EMG at 1 kHz or more"
            )
        if self.lowpass_hz >= nyquist:
            raise IsotonicError(f"envelope low-pass {self.lowpass_hz:g} Hz is not below Nyquist at {fs_hz:g} Hz")
        return self.band_low_hz, high

    def to_dict(self) -> dict:
        """Plain dictionary of the parameters (for the JSON output)."""
        return asdict(self)

    def describe(self, fs_hz: float | None = None) -> str:
        """One sentence for the report saying what was done to the EMG.

        Parameters
        ----------
        fs_hz : float, optional
            Sampling rate; when given, the band-pass edges effective at that rate are stated.
        """
        low, high = (self.band_low_hz, self.band_high_hz) if fs_hz is None else self.band_hz(fs_hz)
        rate = "" if fs_hz is None else f" (raw EMG at {fs_hz:g} Hz)"
        return (
            f"Raw EMG{rate} band-passed {low:g}-{high:g} Hz (Butterworth, order {self.band_order} per edge), "
            f"full-wave rectified, low-passed at {self.lowpass_hz:g} Hz (Butterworth, order {self.lowpass_order}); "
            "all filters zero-phase (forward-backward, second-order sections)"
            + ("; filter undershoot below zero clipped. " if self.clip_negative else ". ")
            + 
            f"Normalised to the highest {self.mvc_window_s:g}-s mean envelope of the MVC trial."
        )


@lru_cache(maxsize=32)
def _band_sos(fs_hz: float, low_hz: float, high_hz: float, order: int) -> np.ndarray:
    return signal.butter(order, [low_hz, high_hz], btype="bandpass", fs=fs_hz, output="sos")


@lru_cache(maxsize=32)
def _low_sos(fs_hz: float, cutoff_hz: float, order: int) -> np.ndarray:
    return signal.butter(order, cutoff_hz, btype="lowpass", fs=fs_hz, output="sos")


def _min_length(sos: np.ndarray) -> int:
    # sosfiltfilt's default odd-extension pad length; a shorter signal cannot be filtered.
    return 3 * (2 * len(sos) + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum())) + 1


def _check_length(x: np.ndarray, sos: np.ndarray, what: str, fs_hz: float) -> None:
    need = _min_length(sos)
    if x.shape[-1] < need:
        raise IsotonicError(
            f"{what} needs at least {need} samples ({need / fs_hz:.3g} s at {fs_hz:g} Hz); got {x.shape[-1]}"
        )


def bandpass(x: np.ndarray, fs_hz: float, params: EnvelopeParams = EnvelopeParams()) -> np.ndarray:
    """Zero-phase Butterworth band-pass.

    Parameters
    ----------
    x : ndarray, shape (..., n)
        Raw EMG, V.
    fs_hz : float
        Sampling rate, Hz.
    params : EnvelopeParams

    Returns
    -------
    ndarray, shape (..., n)
        Band-passed EMG, V.
    """
    low, high = params.band_hz(fs_hz)
    sos = _band_sos(float(fs_hz), low, high, params.band_order)
    x = np.asarray(x, dtype=float)
    _check_length(x, sos, "EMG band-pass", fs_hz)
    return signal.sosfiltfilt(sos, x, axis=-1)


def rectify(x: np.ndarray) -> np.ndarray:
    """Full-wave rectification, ``|x|`` (same shape and unit as `x`)."""
    return np.abs(x)


def lowpass(x: np.ndarray, fs_hz: float, params: EnvelopeParams = EnvelopeParams()) -> np.ndarray:
    """Zero-phase Butterworth low-pass at ``params.lowpass_hz`` (unit DC gain).

    Parameters
    ----------
    x : ndarray, shape (..., n)
        Rectified EMG, V.
    fs_hz : float
        Sampling rate, Hz.

    Returns
    -------
    ndarray, shape (..., n)
        Envelope, V.
    """
    params.band_hz(fs_hz)  # validates the cut-off against Nyquist
    sos = _low_sos(float(fs_hz), params.lowpass_hz, params.lowpass_order)
    x = np.asarray(x, dtype=float)
    _check_length(x, sos, "EMG envelope low-pass", fs_hz)
    # Even (mirror) padding over one period of the cut-off: the default odd padding reflects the
    # signal about its first sample, which for a rectified, noisy signal is a random level and
    # leaves a transient of about 1/cut-off at each end; a mirror keeps the level statistics.
    padlen = _lowpass_padlen(x.shape[-1], fs_hz, params)
    return signal.sosfiltfilt(sos, x, axis=-1, padtype="even", padlen=padlen)


def _lowpass_padlen(n: int, fs_hz: float, params: EnvelopeParams) -> int:
    return int(min(n - 1, round(fs_hz / params.lowpass_hz)))


def _check_envelope_input(x: np.ndarray, fs_hz: float, params: EnvelopeParams) -> None:
    """What `bandpass` and then `lowpass` refuse, in their order, with their messages."""
    low, high = params.band_hz(fs_hz)
    _check_length(x, _band_sos(float(fs_hz), low, high, params.band_order), "EMG band-pass", fs_hz)
    _check_length(x, _low_sos(float(fs_hz), params.lowpass_hz, params.lowpass_order), "EMG envelope low-pass", fs_hz)


def linear_envelopes(xs: list[np.ndarray], fs_hz: float, params: EnvelopeParams = EnvelopeParams()) -> list[np.ndarray]:
    """`linear_envelope` of several contiguous 1-D streams at once (the runs of a session).

    The same numbers as scipy's band-pass, rectify and low-pass chain (``bandpass``, ``rectify``,
    ``lowpass``) on each stream, bit for bit on x86-64: the filters run through
    :func:`analysis.filtering.sosfiltfilt_many` (scipy's arithmetic, two streams interleaved), in
    about 55 % of scipy's time for a session's EMG (22 against 37-43 ms).

    Parameters
    ----------
    xs : list of ndarray, each shape (n_i,)
        Raw EMG, V.
    fs_hz : float
    params : EnvelopeParams

    Returns
    -------
    list of ndarray, each shape (n_i,)
        Envelopes, V.

    Raises
    ------
    IsotonicError
        As `linear_envelope`, for the first stream it refuses.
    """
    from analysis.filtering import sosfiltfilt_many

    xs = [np.asarray(x, dtype=float) for x in xs]
    for x in xs:
        if x.ndim != 1:
            raise IsotonicError(f"linear_envelopes takes 1-D streams, got shape {x.shape}")
        _check_envelope_input(x, fs_hz, params)
    if not xs:
        return []
    low, high = params.band_hz(fs_hz)
    band = sosfiltfilt_many(_band_sos(float(fs_hz), low, high, params.band_order), xs)
    rect = [rectify(b) for b in band]
    env = sosfiltfilt_many(_low_sos(float(fs_hz), params.lowpass_hz, params.lowpass_order), rect, padtype="even",
                           padlen=[_lowpass_padlen(r.shape[0], fs_hz, params) for r in rect])
    # The mirror padding of the low-pass: see `lowpass`.
    return [np.maximum(e, 0.0) for e in env] if params.clip_negative else env


def linear_envelope(x: np.ndarray, fs_hz: float, params: EnvelopeParams = EnvelopeParams()) -> np.ndarray:
    """Linear envelope of one contiguous raw-EMG stream: band-pass, rectify, low-pass.

    Parameters
    ----------
    x : ndarray, shape (..., n)
        Raw EMG, V, uniformly sampled (no gaps; see `stream_envelope` for gapped streams).
    fs_hz : float
        Sampling rate, Hz (2 kHz and 8 kHz are the rates in use).
    params : EnvelopeParams

    Returns
    -------
    ndarray, shape (..., n)
        Envelope, V, non-negative unless ``params.clip_negative`` is off. Its mean equals the mean
        of the rectified band-passed signal (the low-pass has unit DC gain); for Gaussian EMG of standard deviation s in the band it is ``s * sqrt(2/pi)``.
    """
    if np.ndim(x) == 1:
        return linear_envelopes([x], fs_hz, params)[0]  # the same numbers, faster
    band = bandpass(x, fs_hz, params)
    rect = rectify(band)
    env = lowpass(rect, fs_hz, params)
    return np.maximum(env, 0.0) if params.clip_negative else env


def contiguous_runs(t_s: np.ndarray, fs_hz: float, tolerance: float = 0.5) -> list[slice]:
    """Split a sample-time vector into runs without gaps.

    A gap is a step larger than ``(1 + tolerance) / fs_hz``, e.g. where a session was resumed or
    EMG blocks were lost. Filtering across a gap would smear the step into the envelope.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Sample times, s, increasing.
    fs_hz : float
        Nominal sampling rate, Hz.

    Returns
    -------
    list of slice
        Index ranges of the contiguous runs, in order.
    """
    t_s = np.asarray(t_s, dtype=float)
    if t_s.size == 0:
        return []
    steps = np.diff(t_s)
    if np.any(steps <= 0):
        raise IsotonicError("EMG sample times are not strictly increasing; the recording is damaged")
    breaks = np.flatnonzero(steps > (1.0 + tolerance) / fs_hz) + 1
    bounds = np.concatenate([[0], breaks, [t_s.size]])
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def stream_envelope(
    t_s: np.ndarray, x: np.ndarray, fs_hz: float, params: EnvelopeParams = EnvelopeParams(), *, runs: list[slice] | None = None
) -> tuple[np.ndarray, list[str]]:
    """Envelope of a recorded raw stream that may contain gaps.

    Each contiguous run is filtered on its own. Runs too short to filter (under about 0.1 s) get
    NaN envelope, which `resample_to_clock` passes on so that the repetitions they touch are
    flagged downstream rather than filled with invented values.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Sample times, s.
    x : ndarray, shape (n,)
        Raw EMG, V.
    fs_hz : float
        Sampling rate, Hz.
    runs : list of slice, optional
        ``contiguous_runs(t_s, fs_hz)`` when the caller already has it (it is not recomputed).

    Returns
    -------
    envelope : ndarray, shape (n,)
        Envelope, V (NaN on runs too short to filter).
    notes : list of str
        One note per gap or unfilterable run, for the issue list.
    """
    t_s = np.asarray(t_s, dtype=float)
    x = np.asarray(x, dtype=float)
    if t_s.shape != x.shape or x.ndim != 1:
        raise IsotonicError(f"EMG times and samples must be 1-D of equal length, got {t_s.shape} and {x.shape}")
    if not np.all(np.isfinite(x)):
        raise IsotonicError("raw EMG contains non-finite samples; the recording is damaged")
    out = np.full_like(x, np.nan)
    notes: list[str] = []
    runs = contiguous_runs(t_s, fs_hz) if runs is None else runs
    usable = []
    for k, run in enumerate(runs):
        if k > 0:
            notes.append(f"EMG gap of {t_s[run.start] - t_s[run.start - 1]:.3f} s at t = {t_s[run.start - 1]:.3f} s")
        try:
            _check_envelope_input(x[run], fs_hz, params)
        except IsotonicError:
            notes.append(
                f"EMG run of {run.stop - run.start} samples at t = {t_s[run.start]:.3f} s too short to filter; left out"
            )
        else:
            usable.append(run)
    # Every run on its own (filtering across a gap would smear it), all of them in one call.
    for run, env in zip(usable, linear_envelopes([x[run] for run in usable], fs_hz, params)):
        out[run] = env
    return out, notes


def mvc_reference(envelope: np.ndarray, fs_hz: float, params: EnvelopeParams = EnvelopeParams()) -> float:
    """MVC reference: the highest mean of the envelope over any window of ``params.mvc_window_s``.

    Why a window mean and not the envelope maximum: a 2 Hz envelope of a stochastic signal still
    carries random peaks, so its single largest sample over-estimates the sustained maximal level
    (and does so by more the longer the trial). The mean over the best sustained second is the
    usual MVC reference, robust to those peaks and to how the subject ramps up and lets go; it is a
    level the subject actually held, so sub-maximal sets come out as fractions below 1.

    Parameters
    ----------
    envelope : ndarray, shape (n,)
        Envelope over the MVC trial, V (NaN samples are not allowed).
    fs_hz : float
        Sampling rate of `envelope`, Hz.
    params : EnvelopeParams

    Returns
    -------
    float
        Reference, V. When the trial is shorter than the window, the mean of the whole trial.

    Raises
    ------
    IsotonicError
        If the trial is empty, contains NaN, or the reference is not positive.
    """
    env = np.asarray(envelope, dtype=float)
    if env.ndim != 1 or env.size == 0:
        raise IsotonicError("the MVC trial holds no EMG samples; the subject cannot be normalised")
    if not np.all(np.isfinite(env)):
        raise IsotonicError("the MVC trial's EMG has gaps or damaged samples; the subject cannot be normalised")
    w = int(min(env.size, max(1, round(params.mvc_window_s * fs_hz))))
    # Moving mean by cumulative sum; subtracting the first value keeps the sums small.
    c = np.concatenate([[0.0], np.cumsum(env - env[0])])
    ref = float((c[w:] - c[:-w]).max() / w + env[0])
    if not ref > 0:
        raise IsotonicError(f"MVC reference is {ref:g} V (no EMG during the MVC trial?); check the electrodes")
    return ref


def normalise(envelope: np.ndarray, reference: float) -> np.ndarray:
    """Envelope as a fraction of the MVC reference (dimensionless; 1 = MVC level).

    Parameters
    ----------
    envelope : ndarray, shape (...)
        Envelope, V.
    reference : float
        MVC reference, V, from `mvc_reference`.
    """
    if not (np.isfinite(reference) and reference > 0):
        raise IsotonicError(f"MVC reference must be a positive number of volts, got {reference!r}")
    return np.asarray(envelope, dtype=float) / reference


def resample_to_clock(t_src_s: np.ndarray, y: np.ndarray, t_dst_s: np.ndarray, *, source_step_s: float | None = None) -> np.ndarray:
    """Linear interpolation of an envelope onto another clock (the 200 Hz device ticks).

    Linear interpolation suffices because the envelope is already low-passed at 2 Hz, far below
    the 100 Hz Nyquist frequency of the device clock: no anti-alias filter is needed and the
    interpolation error of a 2 Hz signal sampled at 2-8 kHz is negligible. Interpolation (rather
    than decimation) also copes with clocks that are not integer multiples or are offset.

    Parameters
    ----------
    t_src_s : ndarray, shape (n,)
        Times of `y`, s, increasing.
    y : ndarray, shape (n,)
        Envelope on the source clock (may hold NaN on unfilterable runs).
    t_dst_s : ndarray, shape (m,)
        Target times, s.
    source_step_s : float, optional
        The source clock's nominal step (``1 / fs``) where the caller knows it; default the
        median step of ``t_src_s`` (a pass over all of it: 5-8 ms for a session's EMG).

    Returns
    -------
    ndarray, shape (m,)
        Interpolated envelope; NaN where a target time lies outside the source span, inside a gap
        of more than two source steps, or next to a NaN source sample.
    """
    return resample_channels_to_clock(t_src_s, [y], t_dst_s, source_step_s=source_step_s)[0]


def resample_channels_to_clock(t_src_s: np.ndarray, ys, t_dst_s: np.ndarray, *, source_step_s: float | None = None) -> list[np.ndarray]:
    """:func:`resample_to_clock` of several channels sampled on one clock (e.g. the ground truth's
    forces): the same result for each, the neighbour search and the source clock's nominal step
    done once.

    Parameters
    ----------
    t_src_s : ndarray, shape (n,)
    ys : sequence of ndarray, each shape (n,)
    t_dst_s : ndarray, shape (m,)
    source_step_s : float, optional
        As :func:`resample_to_clock`.

    Returns
    -------
    list of ndarray, each shape (m,)
    """
    t_src_s = np.asarray(t_src_s, dtype=float)
    t_dst_s = np.asarray(t_dst_s, dtype=float)
    ys = [np.asarray(y, dtype=float) for y in ys]
    if t_src_s.size < 2:
        return [np.full(t_dst_s.shape, np.nan) for _ in ys]
    inside = (t_dst_s >= t_src_s[0]) & (t_dst_s <= t_src_s[-1])
    td = t_dst_s[inside]
    # Right neighbour index; the value is valid only if both neighbours are finite and close.
    j = np.clip(np.searchsorted(t_src_s, td, side="left"), 1, t_src_s.size - 1)
    if source_step_s is not None and not float(source_step_s) > 0:
        raise IsotonicError(f"the source clock's step must be positive, got {source_step_s!r} s")
    dt_nominal = np.median(np.diff(t_src_s)) if source_step_s is None else float(source_step_s)
    close = t_src_s[j] - t_src_s[j - 1] <= 2.0 * dt_nominal
    outs = []
    for y in ys:
        out = np.full(t_dst_s.shape, np.nan)
        finite = np.isfinite(y)
        ok = close & finite[j] & finite[j - 1]
        vals = np.interp(td, t_src_s, y if finite.all() else np.where(finite, y, 0.0))
        out[inside] = np.where(ok, vals, np.nan)
        outs.append(out)
    return outs
