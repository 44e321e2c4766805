"""analysis.filtering: zero-phase SOS filtering of several signals, bit for bit scipy's."""

from __future__ import annotations

import platform

import numpy as np
import pytest
from scipy import signal

from analysis.emg import EnvelopeParams, bandpass, linear_envelope, linear_envelopes, lowpass, rectify, stream_envelope
from analysis.filtering import pad_length, sosfiltfilt_many
from subjects.errors import IsotonicError

FS = 2000.0
BAND = signal.butter(4, [20.0, 450.0], btype="bandpass", fs=FS, output="sos")
LOW = signal.butter(4, 2.0, btype="lowpass", fs=FS, output="sos")
# scipy's x86-64 wheels are built for the baseline instruction set (no fused multiply-add), as numba
# compiles without fast-math: the same operations, so the same bits. Where a compiler may fuse
# (aarch64's default), the two agree to rounding.
EXACT = platform.machine().lower() in ("x86_64", "amd64")


def same(a, b) -> bool:
    return np.array_equal(a, b) if EXACT else bool(np.allclose(a, b, rtol=1e-12, atol=1e-18))


def _signals(lengths, seed=0):
    rng = np.random.default_rng(seed)
    # EMG-like: noise with a slow amplitude, plus an offset (the pads' level matters).
    return [1e-4 * (0.2 + np.abs(np.sin(np.arange(n) / 700.0))) * rng.standard_normal(n) + 3e-6 for n in lengths]


@pytest.mark.parametrize("lengths", [[5000], [4000, 4000], [9000, 3000, 3001], [2500, 7000, 7000, 1200, 6000], []])
@pytest.mark.parametrize("sos, kwargs", [(BAND, {}), (LOW, {"padtype": "even", "padlen": 1000}), (BAND, {"padlen": 0}),
                                         (LOW, {"padtype": "odd", "padlen": 37})])
def test_equals_scipy_sosfiltfilt_bit_for_bit(lengths, sos, kwargs):
    xs = _signals(lengths)
    got = sosfiltfilt_many(sos, xs, **kwargs)
    assert len(got) == len(xs)
    for x, y in zip(xs, got):
        assert same(y, signal.sosfiltfilt(sos, x, **kwargs))


def test_a_pad_length_per_signal():
    xs = _signals([3000, 800, 5000], seed=1)
    pads = [1000, 799, 400]
    got = sosfiltfilt_many(LOW, xs, padtype="even", padlen=pads)
    for x, p, y in zip(xs, pads, got):
        assert same(y, signal.sosfiltfilt(LOW, x, padtype="even", padlen=p))
    with pytest.raises(ValueError, match="2 pad lengths for 3 signals"):
        sosfiltfilt_many(LOW, xs, padlen=[10, 10])


def test_the_default_pad_is_scipys():
    assert pad_length(BAND) == 3 * (2 * len(BAND) + 1 - min((BAND[:, 2] == 0).sum(), (BAND[:, 5] == 0).sum()))


def test_refuses_what_scipy_refuses():
    with pytest.raises(ValueError, match="greater than padlen"):
        sosfiltfilt_many(BAND, [np.ones(pad_length(BAND))])
    with pytest.raises(ValueError, match="1-D"):
        sosfiltfilt_many(BAND, [np.ones((2, 500))])
    with pytest.raises(ValueError, match="padtype"):
        sosfiltfilt_many(BAND, [np.ones(500)], padtype="constant")
    with pytest.raises(ValueError, match="shape"):
        sosfiltfilt_many(BAND[:, :5], [np.ones(500)])


def test_the_inputs_are_left_alone():
    xs = _signals([3000, 2000])
    before = [x.copy() for x in xs]
    sosfiltfilt_many(BAND, xs)
    assert all(np.array_equal(a, b) for a, b in zip(xs, before))


def _scipy_envelope(x, fs, p):
    env = lowpass(rectify(bandpass(x, fs, p)), fs, p)
    return np.maximum(env, 0.0) if p.clip_negative else env


@pytest.mark.parametrize("params", [EnvelopeParams(), EnvelopeParams(clip_negative=False, lowpass_order=6)])
def test_envelopes_equal_the_scipy_chain(params):
    xs = _signals([6000, 2500, 900, 6000], seed=2)  # 900: the low-pass pad shrinks to n - 1
    for x, env in zip(xs, linear_envelopes(xs, FS, params)):
        assert same(env, _scipy_envelope(x, FS, params))
        assert np.array_equal(linear_envelope(x, FS, params), env)
    # Several channels at once (..., n) still go through scipy, the same numbers.
    stack = np.stack([xs[0], xs[3]])
    assert same(linear_envelope(stack, FS, params), _scipy_envelope(stack, FS, params))


def test_envelopes_refuse_a_stream_too_short():
    with pytest.raises(IsotonicError, match="EMG band-pass needs at least"):
        linear_envelopes(_signals([5000, 20]), FS)


def test_stream_envelope_leaves_out_a_short_run_and_filters_the_others_as_scipy():
    x = np.concatenate(_signals([4000, 20, 3000], seed=3))
    t = np.concatenate([np.arange(4000), 5000 + np.arange(20), 7000 + np.arange(3000)]) / FS
    env, notes = stream_envelope(t, x, FS)
    assert np.isnan(env[4000:4020]).all()
    assert same(env[:4000], _scipy_envelope(x[:4000], FS, EnvelopeParams()))
    assert same(env[4020:], _scipy_envelope(x[4020:], FS, EnvelopeParams()))
    assert sum("too short to filter" in n for n in notes) == 1
