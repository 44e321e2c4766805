"""Voluntary movement: pace, smoothness, range, variability, posture and the MVC trial."""

from __future__ import annotations

import numpy as np
import pytest

from subjects.cohort import generate_cohort, subject_streams
from subjects.errors import IsotonicError
from subjects.movement import (
    PHASE_CONCENTRIC,
    PHASE_MVC_HOLD,
    PHASE_REST,
    mvc_movement,
    set_movement,
)

COHORT = generate_cohort(20, seed=3)


@pytest.fixture(scope="module")
def sets():
    out = []
    for s in COHORT:
        rng = subject_streams(3, s.id)["movement"]
        out.append((s, [set_movement(s, rng) for _ in range(2)]))
    return out


def test_concentric_is_slow_monotone_and_spans_90_to_45(sets):
    for s, movs in sets:
        for m in movs:
            assert m.n_reps == 10
            for a, b in zip(m.rep_start_idx, m.rep_end_idx):
                v = m.knee_velocity_deg_s[a:b]
                assert np.all(m.phase[a:b] == PHASE_CONCENTRIC) and np.all(m.rep_index[a:b] >= 0)
                assert -v.min() < 45.0  # paper 4.1: concentric < 45 deg/s
                assert v.max() <= 1e-9  # extension only (knee flexion decreases)
                assert 88.0 <= m.knee_flexion_deg[a] <= 93.0
                assert 42.0 <= m.knee_flexion_deg[b] <= 47.0  # the first sample after the extension
                assert m.knee_flexion_deg[a] - m.knee_flexion_deg[b] > 41.0


def test_starts_and_stops_are_smooth(sets):
    fs = 200.0
    for _, movs in sets:
        m = movs[0]
        v = m.knee_velocity_deg_s
        # Velocity matches the angle, is continuous, and vanishes where each extension starts and ends.
        np.testing.assert_allclose(np.gradient(m.knee_flexion_deg, 1 / fs)[1:-1], v[1:-1], atol=0.05)
        assert np.abs(np.diff(v)).max() * fs < 400.0  # no velocity jumps: acceleration < 400 deg/s^2
        for a, b in zip(m.rep_start_idx, m.rep_end_idx):
            assert abs(v[a]) < 1e-9 and abs(v[b - 1]) < 0.5 and abs(v[b]) < 1e-9
        assert m.phase[0] == PHASE_REST and m.phase[-1] == PHASE_REST
        assert m.knee_flexion_deg[-1] > 87.0  # back near 90 at the end of the set


def test_repetitions_vary_within_a_set_and_between_sets(sets):
    s, (m1, m2) = sets[0]
    dur = (m1.rep_end_idx - m1.rep_start_idx) / m1.fs_hz
    assert np.ptp(dur) > 0.02
    assert np.ptp(m1.knee_flexion_deg[m1.rep_start_idx]) > 0.1
    assert m1.n_samples != m2.n_samples or not np.array_equal(m1.knee_flexion_deg, m2.knee_flexion_deg)
    # The subject's habit sets the pace: mean concentric duration near the habitual one.
    assert np.mean(dur) == pytest.approx(s.movement.concentric_duration_s, rel=0.1)


def test_hip_and_ankle_stay_near_the_seated_posture(sets):
    for s, movs in sets:
        m = movs[0]
        p = s.posture
        # Coupling, drift and the repetition-to-repetition offsets (4 SD bounds 10 draws comfortably).
        assert np.abs(m.hip_flexion_deg - p.hip_flexion_deg).max() < p.hip_coupling_deg * 1.1 + 5 * p.hip_drift_sd_deg + 4 * p.hip_rep_sd_deg
        assert np.abs(m.ankle_dorsiflexion_deg - p.ankle_dorsiflexion_deg).max() < (
            abs(p.ankle_coupling_deg) * 1.1 + 5 * p.ankle_drift_sd_deg + 4 * p.ankle_rep_sd_deg
        )
        assert np.std(np.diff(m.hip_flexion_deg)) < 0.05  # slow drift, no jitter at 200 Hz


def test_indices_and_cycles_are_consistent(sets):
    m = sets[1][1][0]
    assert set(np.unique(m.rep_index)) == {-1, *range(10)}
    assert np.all(np.diff(m.cycle_index) >= 0)
    assert np.all(m.cycle_index[m.rep_start_idx] == np.arange(10))
    assert m.t_s[1] - m.t_s[0] == pytest.approx(1 / 200)


def test_same_stream_same_movement_and_bad_arguments():
    s = COHORT[0]
    a = set_movement(s, subject_streams(3, s.id)["movement"], 4)
    b = set_movement(s, subject_streams(3, s.id)["movement"], 4)
    np.testing.assert_array_equal(a.knee_flexion_deg, b.knee_flexion_deg)
    np.testing.assert_array_equal(a.hip_flexion_deg, b.hip_flexion_deg)
    with pytest.raises(IsotonicError):
        set_movement(s, subject_streams(3, 1)["movement"], 0)


def test_mvc_movement_is_isometric_ramp_hold():
    s = COHORT[2]
    m = mvc_movement(s, subject_streams(3, s.id)["mvc"])
    assert np.all(m.knee_flexion_deg == s.mvc.knee_flexion_deg)
    assert m.effort[0] == 0 and m.effort[-1] == 0
    hold = m.phase == PHASE_MVC_HOLD
    assert np.all(m.effort[hold] == 1.0) and hold.sum() == int(round(s.mvc.hold_s * 200))
    # Smooth ramp and release: a minimum-jerk step over n samples changes by at most 1.875/n per sample.
    assert np.abs(np.diff(m.effort)).max() < 1.9 / (min(s.mvc.ramp_s, s.mvc.release_s) * 200)


def test_the_cached_warp_grid_is_the_one_computed_per_repetition():
    """set_movement normalises each warp on cosines computed once per process (_warp_cosines):
    the numbers of computing them for every repetition, products with the modes included."""
    from subjects.movement import _warp_cosines

    fresh = np.cos(np.pi * np.outer(np.linspace(0.0, 1.0, 513), np.arange(1, 4)))
    assert _warp_cosines(3).tobytes() == fresh.tobytes() and not _warp_cosines(3).flags.writeable
    for modes in np.random.default_rng(4).standard_normal((20, 3)):
        assert (_warp_cosines(3) @ modes).tobytes() == (fresh @ modes).tobytes()


def test_the_codes_repeated_per_segment_are_those_filled_per_segment():
    """set_movement repeats each segment's phase, repetition and cycle code once at the end
    (np.repeat) instead of filling an array per segment: the digest of five subjects' codes (dtypes
    included) as the per-segment np.full version gave them."""
    import hashlib

    h = hashlib.sha256()
    for s in generate_cohort(5, seed=3):
        m = set_movement(s, subject_streams(3, s.id)["movement"], 10)
        for a in (m.phase, m.rep_index, m.cycle_index):
            h.update(a.dtype.str.encode())
            h.update(a.tobytes())
    assert h.hexdigest() == "bb92a8c37bd9389d771cee0b24ad10fea78b4b3e6252ceec01a98da13fe7ad79"
