"""Linear envelope: known amplitudes on synthetic noise, and the chain on a real recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import signal

from analysis.emg import (
    EnvelopeParams,
    bandpass,
    contiguous_runs,
    linear_envelope,
    mvc_reference,
    normalise,
    rectify,
    resample_to_clock,
    stream_envelope,
)
from subjects.errors import IsotonicError

REAL_EMG = Path(__file__).resolve().parents[3] / "shared" / "data" / "real-emg" / "analogs.csv"
CHANNELS = [f"EMG{i}" for i in range(1, 11)]


def _power_gain(fs_hz: float, params: EnvelopeParams) -> float:
    """Fraction of white-noise power that the zero-phase band-pass passes: mean of |H|^4 over
    [0, Nyquist] (forward-backward filtering applies |H|^2 to the power twice)."""
    low, high = params.band_hz(fs_hz)
    sos = signal.butter(params.band_order, [low, high], btype="bandpass", fs=fs_hz, output="sos")
    _, h = signal.sosfreqz(sos, worN=1 << 16, fs=fs_hz)
    return float(np.mean(np.abs(h) ** 4))


@pytest.mark.parametrize("fs_hz", [2000.0, 8000.0])
def test_envelope_of_gaussian_noise_has_rectified_mean(fs_hz):
    # Band-passed Gaussian noise of SD s has rectified mean s*sqrt(2/pi); white noise of SD sigma
    # comes out of the band-pass with SD sigma*sqrt(power gain).
    rng = np.random.default_rng(7)
    sigma = 3e-4
    x = sigma * rng.standard_normal(int(20 * fs_hz))
    p = EnvelopeParams()
    env = linear_envelope(x, fs_hz, p)
    s_band = sigma * np.sqrt(_power_gain(fs_hz, p))
    interior = slice(int(fs_hz), -int(fs_hz))
    assert env[interior].mean() == pytest.approx(s_band * np.sqrt(2 / np.pi), rel=0.02)
    # The 2 Hz envelope of stationary noise is nearly flat: fluctuations of a few percent.
    assert env[interior].std() / env[interior].mean() < 0.1


def test_envelope_follows_an_amplitude_step():
    fs = 2000.0
    rng = np.random.default_rng(3)
    t = np.arange(int(12 * fs)) / fs
    amp = np.where(t < 6, 1e-4, 4e-4)
    # Noise already inside the band, so its SD is the amplitude.
    n = signal.sosfiltfilt(signal.butter(4, [40, 300], "bandpass", fs=fs, output="sos"), rng.standard_normal(t.size))
    x = amp * n / n.std()
    env = linear_envelope(x, fs)
    ratio = env[(t > 8) & (t < 11)].mean() / env[(t > 1) & (t < 5)].mean()
    assert ratio == pytest.approx(4.0, rel=0.05)


def test_parameters_validate_and_describe():
    p = EnvelopeParams()
    assert p.band_hz(2000) == (20.0, 450.0)
    # At 600 Hz the 450 Hz edge would be above Nyquist: clipped to 0.9 * 300 Hz.
    assert p.band_hz(600) == (20.0, pytest.approx(270.0))
    with pytest.raises(IsotonicError):
        p.band_hz(40)
    with pytest.raises(IsotonicError):
        EnvelopeParams(band_low_hz=500, band_high_hz=450)
    text = p.describe(8000)
    assert "20-450 Hz" in text and "2 Hz" in text and "MVC" in text
    assert EnvelopeParams(lowpass_order=2).to_dict()["lowpass_order"] == 2


def test_second_order_sections_are_stable_at_8khz():
    # A step through the 2 Hz low-pass at 8 kHz settles to the step height: the (b, a) form of
    # an order-6 filter here would blow up or drift.
    fs = 8000.0
    x = np.concatenate([np.zeros(int(4 * fs)), np.ones(int(4 * fs))])
    y = signal.sosfiltfilt(signal.butter(6, 2.0, fs=fs, output="sos"), x)
    assert np.all(np.isfinite(y))
    assert y[-int(fs) :].mean() == pytest.approx(1.0, abs=1e-3)
    env = linear_envelope(np.random.default_rng(0).standard_normal(int(6 * fs)), fs, EnvelopeParams(lowpass_order=6))
    assert np.all(np.isfinite(env)) and env.min() >= 0


def test_mvc_reference_is_best_one_second_mean():
    fs = 100.0
    rng = np.random.default_rng(1)
    env = rng.uniform(0.5, 1.0, 450)
    env[200:300] += 2.0
    w = 100
    brute = max(env[i : i + w].mean() for i in range(env.size - w + 1))
    assert mvc_reference(env, fs) == pytest.approx(brute, rel=1e-12)
    # A trial shorter than the window: its mean.
    assert mvc_reference(env[:50], fs) == pytest.approx(env[:50].mean())
    with pytest.raises(IsotonicError):
        mvc_reference(np.zeros(0), fs)
    with pytest.raises(IsotonicError):
        mvc_reference(np.zeros(200), fs)
    with pytest.raises(IsotonicError):
        normalise(env, 0.0)
    assert np.allclose(normalise(env, 2.0), env / 2.0)


def test_resample_to_device_clock_and_gaps():
    fs = 2000.0
    t = np.arange(0, 5, 1 / fs)
    y = 1.0 + 0.5 * np.sin(2 * np.pi * 1.0 * t)
    t_dev = np.arange(-0.1, 5.1, 1 / 200)
    r = resample_to_clock(t, y, t_dev)
    inside = (t_dev >= 0) & (t_dev <= t[-1])
    assert np.all(np.isnan(r[~inside]))
    assert np.max(np.abs(r[inside] - (1.0 + 0.5 * np.sin(2 * np.pi * t_dev[inside])))) < 1e-5
    # A gap in the source: no values invented across it.
    keep = (t < 2.0) | (t > 3.0)
    r = resample_to_clock(t[keep], y[keep], t_dev)
    assert np.all(np.isnan(r[(t_dev > 2.0) & (t_dev < 3.0)]))
    assert np.all(np.isfinite(r[(t_dev > 0.5) & (t_dev < 1.9)]))


def test_stream_envelope_filters_runs_separately():
    fs = 2000.0
    rng = np.random.default_rng(5)
    t = np.concatenate([np.arange(0, 4, 1 / fs), np.arange(10, 14, 1 / fs), [20.0, 20.0005]])
    x = 1e-4 * rng.standard_normal(t.size)
    runs = contiguous_runs(t, fs)
    assert [(r.start, r.stop) for r in runs] == [(0, 8000), (8000, 16000), (16000, 16002)]
    env, notes = stream_envelope(t, x, fs)
    assert np.all(np.isfinite(env[:16000])) and np.all(np.isnan(env[16000:]))
    assert len(notes) == 3 and "too short" in notes[-1]
    with pytest.raises(IsotonicError):
        contiguous_runs(np.array([0.0, 1.0, 0.5]), fs)


@pytest.fixture(scope="module")
def real_emg() -> np.ndarray:
    if not REAL_EMG.exists():
        pytest.skip(f"real EMG recording not found at {REAL_EMG} (a copy of shared/ must sit beside the repo)")
    frame = pd.read_csv(REAL_EMG, skiprows=3, low_memory=False)
    frame = frame.iloc[1:]  # the units row
    return frame[CHANNELS].astype(float).to_numpy().T  # (10, n) volts at 2000 Hz


def test_real_recording_envelope(real_emg):
    fs = 2000.0
    p = EnvelopeParams()
    env = linear_envelope(real_emg, fs, p)
    rect = rectify(bandpass(real_emg, fs, p))
    assert env.shape == real_emg.shape
    assert np.all(env >= 0)
    assert np.all(env.mean(axis=1) > 0)
    # Unit DC gain: the envelope's mean is the rectified mean (clipping of ringing moves it < 0.5 %).
    assert np.allclose(env.mean(axis=1), rect.mean(axis=1), rtol=5e-3)
    # Before clipping, the ringing below zero is a small fraction of each channel's peak.
    raw = linear_envelope(real_emg, fs, EnvelopeParams(clip_negative=False))
    assert np.all(raw.min(axis=1) > -0.05 * raw.max(axis=1))
    # Smooth: (almost) no power above 5 Hz, while the rectified signal has most of it there.
    f, p_env = signal.welch(env - env.mean(axis=1, keepdims=True), fs=fs, nperseg=4096, axis=-1)
    _, p_rect = signal.welch(rect - rect.mean(axis=1, keepdims=True), fs=fs, nperseg=4096, axis=-1)
    hi = f > 5.0
    assert np.all(p_env[:, hi].sum(axis=1) / p_env.sum(axis=1) < 1e-3)
    assert np.all(p_rect[:, hi].sum(axis=1) / p_rect.sum(axis=1) > 0.5)


def test_real_recording_same_envelope_at_8khz(real_emg):
    # The same signal up-sampled to the amplifier's 8 kHz gives the same envelope.
    env2 = linear_envelope(real_emg, 2000.0)
    env8 = linear_envelope(signal.resample_poly(real_emg, 4, 1, axis=-1), 8000.0)
    interior = slice(2000, -2000)
    err = np.abs(env8[:, ::4][:, interior] - env2[:, interior]).max(axis=1)
    assert np.all(err < 0.03 * env2.mean(axis=1))


def test_channels_resampled_together_equal_each_resampled_alone():
    from analysis.emg import resample_channels_to_clock, resample_to_clock

    rng = np.random.default_rng(3)
    t_src = np.concatenate([np.arange(0.0, 2.0, 0.005), np.arange(2.5, 4.0, 0.005)])  # a gap
    a = np.sin(t_src)
    b = rng.normal(size=t_src.size)
    b[100:103] = np.nan
    t_dst = np.linspace(-0.1, 4.2, 700)
    together = resample_channels_to_clock(t_src, [a, b], t_dst)
    for y, out in zip((a, b), together):
        np.testing.assert_array_equal(out, resample_to_clock(t_src, y, t_dst))
    assert np.isnan(together[0][(t_dst > 2.01) & (t_dst < 2.49)]).all() and np.isfinite(together[0][(t_dst > 0) & (t_dst < 1.9)]).all()


def test_a_known_source_step_gives_what_the_median_step_gives():
    fs = 2000.0
    # Two runs with a rest between them, sample times as a recording counts them.
    t = np.concatenate([0.5 + np.arange(3000) / fs, 4.0 + np.arange(2000) / fs])
    y = np.abs(np.sin(t))
    t_dev = np.arange(0.0, 6.0, 1 / 200.0)
    median = resample_to_clock(t, y, t_dev)
    known = resample_to_clock(t, y, t_dev, source_step_s=1.0 / fs)
    assert np.array_equal(known, median, equal_nan=True)
    assert np.isnan(known[(t_dev > 2.0) & (t_dev < 4.0)]).all() and np.isfinite(known[(t_dev > 0.6) & (t_dev < 1.9)]).all()
    with pytest.raises(IsotonicError, match="step must be positive"):
        resample_to_clock(t, y, t_dev, source_step_s=0.0)
