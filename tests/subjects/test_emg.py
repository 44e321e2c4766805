"""Synthetic surface EMG against its model and against the real 2 kHz recording; reproducibility."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.signal import welch

from subjects.cohort import generate_cohort, make_subject, subject_streams
from subjects.emg import (
    amplitude_of_activation,
    colored_noise,
    mvc_trial,
    shwedyk_median_frequency_hz,
    shwedyk_psd,
    synthesize_emg,
)
from subjects.errors import IsotonicError
from subjects.movement import PHASE_MVC_HOLD, set_movement

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real-emg" / "analogs.csv"
FS = 2000.0


def _welch_mdf(x: np.ndarray, fs: float = FS) -> float:
    f, p = welch(x - x.mean(), fs=fs, nperseg=1024)
    c = np.cumsum(p)
    return float(f[np.searchsorted(c, c[-1] / 2)])


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x - x.mean()) ** 2)))


@pytest.fixture(scope="module")
def real_stats():
    df = pd.read_csv(REAL, skiprows=3).iloc[1:]  # drop the units row
    chans = [df[f"EMG{i}"].astype(float).to_numpy() for i in range(1, 11)]
    return np.array([_welch_mdf(x) for x in chans]), np.array([_rms(x) for x in chans])


@pytest.fixture(scope="module")
def cohort_mvc():
    out = []
    for s in generate_cohort(20, seed=5):
        trial = mvc_trial(s, subject_streams(5, s.id)["mvc"], FS)
        hold = np.repeat(trial.movement.phase == PHASE_MVC_HOLD, int(FS / 200))
        out.append((s, trial, trial.emg.samples_V[hold]))
    return out


def test_real_recording_is_what_its_readme_says(real_stats):
    mdf, rms = real_stats
    assert 50 < mdf.min() < 56 and 128 < mdf.max() < 134
    assert 2.5e-5 < rms.min() < 3e-5 and 5.3e-4 < rms.max() < 5.7e-4


def test_mvc_emg_is_like_real_surface_emg(cohort_mvc, real_stats):
    mdf_real, rms_real = real_stats
    for s, _, x in cohort_mvc:
        # Median frequency inside the real channels' range (and the stated 53-131 Hz).
        assert mdf_real.min() <= _welch_mdf(x) <= mdf_real.max(), s.id
        # MVC RMS inside the real channels' RMS range (the documented band of emg.gain).
        assert rms_real.min() <= _rms(x) <= rms_real.max(), s.id
    rms_all = [_rms(x) for _, _, x in cohort_mvc]
    assert 1e-4 < np.median(rms_all) < 5e-4  # "a few 1e-4 V" at MVC


def test_documented_spectrum_ranges_give_the_stated_median_frequencies():
    from subjects.cohort import load_cohort_config

    cfg = load_cohort_config()
    fh, ratio = cfg.dist("emg.f_high_hz"), cfg.dist("emg.f_low_ratio")
    corners = [shwedyk_median_frequency_hz(r * h, h) for h in (fh.low, fh.high) for r in (ratio.low, ratio.high)]
    assert 53.0 <= min(corners) and max(corners) <= 131.0
    assert shwedyk_median_frequency_hz(60, 120) == pytest.approx(96, abs=1.5)  # model-notes' example


def test_carrier_has_the_shwedyk_spectrum_and_unit_variance():
    rng = np.random.default_rng(1)
    x = colored_noise(rng, 400_000, FS, lambda f: shwedyk_psd(f, 55.0, 110.0))
    assert np.var(x) == pytest.approx(1.0, rel=0.02)
    f, p = welch(x, fs=FS, nperseg=1024)
    model = shwedyk_psd(f, 55.0, 110.0)
    band = (f > 20) & (f < 500)
    ratio = p[band] / model[band]
    assert np.std(ratio) / np.mean(ratio) < 0.1


def _linear_subject(**changes):
    s = make_subject(5, 2)
    return dataclasses.replace(s, emg=dataclasses.replace(s.emg, **changes))


def test_envelope_is_proportional_to_activation_and_its_spread_grows():
    s = _linear_subject(nonlinearity=0.0, crosstalk_fraction=0.0, baseline_rms_V=0.0)
    rng = np.random.default_rng(2)
    levels = np.array([0.1, 0.2, 0.4, 0.8])
    mean_rect, sd_rect = [], []
    for a in levels:
        act = np.full(4000, a)  # 20 s at 200 Hz
        x = synthesize_emg(s, rng, act, np.zeros_like(act)).samples_V
        mean_rect.append(np.abs(x).mean())
        sd_rect.append(np.abs(x).std())
    mean_rect, sd_rect = np.array(mean_rect), np.array(sd_rect)
    # Envelope proportional to activation: rectified mean / activation constant, = gain sqrt(2/pi).
    np.testing.assert_allclose(mean_rect / levels, s.emg.gain * np.sqrt(2 / np.pi), rtol=0.02)
    # Signal-dependent noise: the rectified spread grows with the level, in proportion.
    assert np.all(np.diff(sd_rect) > 0)
    np.testing.assert_allclose(sd_rect / mean_rect, np.sqrt(np.pi / 2 - 1), rtol=0.03)


def test_nonlinear_amplitude_crosstalk_baseline_and_delay():
    b = 0.5
    a = np.linspace(0, 1, 11)
    amp = amplitude_of_activation(a, b)
    assert amp[-1] == 1.0 and np.all(np.diff(amp) > 0) and np.all(amp[1:-1] < a[1:-1])
    s = _linear_subject(nonlinearity=0.0, crosstalk_fraction=0.2, baseline_rms_V=5e-6, delay_s=0.05)
    rng = np.random.default_rng(3)
    zeros = np.zeros(2000)
    quiet = synthesize_emg(s, rng, zeros, zeros).samples_V
    assert _rms(quiet) == pytest.approx(5e-6, rel=0.03)
    vasti_only = synthesize_emg(s, rng, zeros, np.full(2000, 0.5)).samples_V
    assert _rms(vasti_only) == pytest.approx(np.hypot(0.2 * 0.5 * s.emg.gain, 5e-6), rel=0.03)
    step = np.where(np.arange(2000) >= 1000, 0.5, 0.0)  # activation steps up at t = 5 s
    x = synthesize_emg(s, rng, step, zeros).samples_V
    t = np.arange(x.size) / FS
    assert np.abs(x[(t > 4.96) & (t < 4.99)]).mean() > 10 * np.abs(x[t < 4.9]).mean()  # EMG leads by 50 ms


def test_rates_lengths_and_errors():
    s = make_subject(5, 1)
    act = np.full(200, 0.3)
    e8 = synthesize_emg(s, np.random.default_rng(0), act, act, fs_hz=8000.0, t0_s=2.0)
    assert e8.n_samples == 8000 and e8.fs_hz == 8000.0 and e8.t_s[0] == 2.0
    assert _welch_mdf(e8.samples_V, 8000.0) == pytest.approx(shwedyk_median_frequency_hz(s.emg.f_low_hz, s.emg.f_high_hz, 8000.0), rel=0.15)
    with pytest.raises(IsotonicError):
        synthesize_emg(s, np.random.default_rng(0), act, act, fs_hz=200.0)
    with pytest.raises(IsotonicError):
        synthesize_emg(s, np.random.default_rng(0), act, act[:-1])


def _generate(args: tuple[int, int]) -> dict[str, np.ndarray]:
    """Everything random one subject produces, from its own streams only."""
    seed, subject_id = args
    s = make_subject(seed, subject_id)
    st = subject_streams(seed, subject_id)
    m = set_movement(s, st["movement"], 3)
    act = np.clip((90 - m.knee_flexion_deg) / 90, 0, 1)
    return {
        "knee": m.knee_flexion_deg,
        "hip": m.hip_flexion_deg,
        "emg": synthesize_emg(s, st["emg"], act, act).samples_V,
        "mvc": mvc_trial(s, st["mvc"]).emg.samples_V,
        "params": np.array([v for v in s.to_dict().values() if isinstance(v, float)]),
    }


def test_identical_arrays_whatever_the_number_of_jobs_and_the_order():
    jobs = [(9, i) for i in range(1, 6)]
    serial = [_generate(j) for j in jobs]
    backwards = [_generate(j) for j in reversed(jobs)][::-1]
    with ProcessPoolExecutor(max_workers=1) as pool:
        one = list(pool.map(_generate, jobs))
    with ProcessPoolExecutor(max_workers=2) as pool:
        two = list(pool.map(_generate, reversed(jobs)))[::-1]
    for other in (backwards, one, two):
        for a, b in zip(serial, other):
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(serial[0]["emg"][:100], serial[1]["emg"][:100])


def _previous_colored_noise(rng, n, fs_hz, power):
    """subjects.noise.colored_noise as it was (the gain computed in every call): the reference."""
    from scipy import fft as sp_fft

    if n <= 0:
        return np.zeros(0)
    m = sp_fft.next_fast_len(max(n, 2), real=True)
    m += m % 2
    f = sp_fft.rfftfreq(m, 1.0 / fs_hz)
    p = np.asarray(power(f), float)
    total = (p[0] + p[-1] + 2.0 * p[1:-1].sum()) / m
    spectrum = sp_fft.rfft(rng.standard_normal(m))
    spectrum *= np.sqrt(p / total)
    return sp_fft.irfft(spectrum, m)[:n]


def _previous_synthesize_emg(subject, rng, a_rf, a_vi, activation_fs_hz=200.0, fs_hz=FS, t0_s=0.0):
    """synthesize_emg as it was (np.interp, then the amplitude, then array expressions): the
    reference for the fused one."""
    from subjects.emg import _upsample

    e = subject.emg
    n = int(round(a_rf.shape[0] * fs_hz / activation_fs_hz))
    env_rf = amplitude_of_activation(_upsample(a_rf, activation_fs_hz, n, fs_hz, e.delay_s), e.nonlinearity)
    env_vi = amplitude_of_activation(_upsample(a_vi, activation_fs_hz, n, fs_hz, e.delay_s), e.nonlinearity)
    c_rf = _previous_colored_noise(rng, n, fs_hz, lambda f: shwedyk_psd(f, e.f_low_hz, e.f_high_hz))
    s = e.crosstalk_spectral_scale
    c_vi = _previous_colored_noise(rng, n, fs_hz, lambda f: shwedyk_psd(f, e.f_low_hz * s, e.f_high_hz * s))
    baseline = rng.standard_normal(n)
    out = env_rf * c_rf
    out += (e.crosstalk_fraction * env_vi) * c_vi
    out *= e.gain
    if e.skin_gain_change:
        out *= 1.0 + e.skin_gain_change * -np.expm1(-(t0_s + np.arange(n) / fs_hz) / e.skin_settle_s)
    out += e.baseline_rms_V * baseline
    return out


def test_fused_interpolation_and_amplitude_equal_np_interp_and_clip_bit_for_bit():
    from subjects.emg import _interp_amplitude, _upsample

    rng = np.random.default_rng(11)
    special = [0.0, 1.0, 0.5, 0.5, 0.5, 2.0, -1.0, 1e-300, np.inf, -np.inf]
    if np.signbit(np.clip(-0.0, 0.0, 1.0)):  # numpy 2's clip keeps -0.0, as the kernel does
        special.append(-0.0)
    a = np.concatenate([rng.uniform(-0.2, 1.2, 3000), special])
    for fs_in, fs_out, lead in ((200.0, 2000.0, 0.03), (200.0, 8000.0, 0.0), (200.0, 2000.0, -0.01), (200.0, 1000.0, 0.5)):
        for nl in (0.0, 0.3):
            n = int(round(a.size * fs_out / fs_in)) + 7  # beyond the last knot too
            ref = amplitude_of_activation(_upsample(a, fs_in, n, fs_out, lead), nl)
            t_in = np.arange(a.size) / fs_in
            out = np.empty(n)
            _interp_amplitude(np.arange(n) / fs_out + lead, t_in, a, nl, out)
            assert out.tobytes() == ref.tobytes()


@pytest.mark.parametrize("fs_hz", [2000.0, 8000.0])
def test_synthesize_emg_equals_the_previous_implementation(fs_hz):
    s = make_subject(4, 3)
    st = subject_streams(4, s.id)
    m = set_movement(s, st["movement"], 2)
    a = np.clip(0.3 + 0.2 * np.sin(np.arange(m.n_samples) / 40.0), 0.0, 1.0)
    a[:50] = 0.0
    new = synthesize_emg(s, np.random.default_rng(5), a, 0.7 * a, fs_hz=fs_hz, t0_s=12.5).samples_V
    ref = _previous_synthesize_emg(s, np.random.default_rng(5), a, 0.7 * a, fs_hz=fs_hz, t0_s=12.5)
    assert new.tobytes() == ref.tobytes()


def test_colored_noise_equals_the_previous_implementation():
    for n, fs, power in ((1, 200.0, lambda f: 1.0 / (1.0 + (f / 0.5) ** 4)), (12_552, 200.0, lambda f: 1.0 / (1.0 + (f / 0.3) ** 4)),
                         (40_221, FS, lambda f: shwedyk_psd(f, 40.0, 120.0))):
        new = colored_noise(np.random.default_rng(n), n, fs, power)
        assert new.tobytes() == _previous_colored_noise(np.random.default_rng(n), n, fs, power).tobytes()


def test_synthesize_emg_equals_the_previous_implementation_in_every_branch():
    """Sets after sets (the cached carrier gains reused), activations outside 0..1, at and beyond
    the knots, NaN, no skin-gain change, a long lead, 8 kHz."""
    s = make_subject(4, 3)
    a = np.clip(0.3 + 0.2 * np.sin(np.arange(3001) / 40.0), 0.0, 1.0)
    a[:50] = 0.0
    a[100:110] = [1.3, -0.2, 1.0, 0.0, np.nan, 0.5, 0.5, np.inf, 0.2, 0.2]
    a[200:205] = np.nan
    flat = dataclasses.replace(s, emg=dataclasses.replace(s.emg, skin_gain_change=0.0))
    late = dataclasses.replace(s, emg=dataclasses.replace(s.emg, delay_s=0.4))
    cases = [(s, 2000.0, 0.0), (s, 2000.0, 61.25), (s, 2000.0, 300.0), (flat, 2000.0, 12.5), (late, 2000.0, 7.0), (s, 8000.0, 3.0)]
    for subject, fs_hz, t0 in cases:
        for rf, vi in ((a, 0.7 * a), (0.5 * a[::-1], a)):
            new = synthesize_emg(subject, np.random.default_rng(21), rf, vi, fs_hz=fs_hz, t0_s=t0).samples_V
            ref = _previous_synthesize_emg(subject, np.random.default_rng(21), rf, vi, fs_hz=fs_hz, t0_s=t0)
            assert new.tobytes() == ref.tobytes()


def test_the_cached_carrier_gain_cannot_be_modified():
    from subjects.emg import _carrier_gain

    g = _carrier_gain(128, FS, 40.0, 120.0)
    with pytest.raises(ValueError):
        g[0] = 1.0
    assert _carrier_gain(128, FS, 40.0, 120.0) is g


@pytest.mark.parametrize("n,fs_hz,t0_s,settle_s", [(1, 2000.0, 0.0, 300.0), (200_003, 2000.0, 1234.56789, 412.3), (77, 8000.0, 3.3e3, 17.0)])
def test_skin_exponent_is_the_array_expression_it_replaces(n, fs_hz, t0_s, settle_s):
    """synthesize_emg's skin-change exponent in one pass (_skin_exponent): the numbers of the four
    array passes it replaces."""
    from subjects.emg import _skin_exponent

    ref = np.arange(n) / fs_hz
    ref += t0_s
    np.negative(ref, out=ref)
    ref /= settle_s
    out = np.empty(n)
    _skin_exponent(fs_hz, t0_s, settle_s, out)
    assert out.tobytes() == ref.tobytes()
