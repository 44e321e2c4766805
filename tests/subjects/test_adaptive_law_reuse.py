"""update_profiles called again and again (the robustness evaluation's repetitions) stays the
single-profile law bit for bit: the reused Q-filter weights follow the bins that change."""

from __future__ import annotations

import numpy as np

from subjects.adaptive_law import AdaptSettings, update_profile, update_profiles


def test_repeated_updates_with_changing_bins_equal_the_single_profile_law():
    rng = np.random.default_rng(11)
    grid = np.linspace(45.0, 90.0, 91)
    R, G = 6, grid.size
    settings = AdaptSettings(gain=0.5, max_step_N=20.0)
    F = rng.uniform(-300.0, 0.0, (R, G))
    fd = rng.uniform(100.0, 400.0, (R, G))
    lo, hi = np.full((R, G), -400.0), np.full((R, G), 50.0)
    S_all = [rng.uniform(-1.5, -0.2, (R, G)) for _ in range(3)]
    S_all[1][2, ::4] = 0.001  # bins without sensitivity: other Q-filter weights
    for step, S in enumerate([S_all[0], S_all[0], S_all[1], S_all[1], S_all[0], S_all[2]]):
        E = rng.uniform(0.2, 1.5, (R, G))
        if step == 3:
            E = np.asfortranarray(E)  # not C-ordered: the row-by-row copy path
        out = update_profiles(F, E, fd, S, grid, force_limits_low_N=lo, force_limits_high_N=hi, settings=settings)
        for r in range(R):
            one = update_profile(F[r], E[r], fd[r], S[r], grid, force_limits_N=(lo[r], hi[r]), settings=settings)
            assert out[r].tobytes() == one.actuator_force_N.tobytes(), (step, r)
        assert not np.array_equal(out, F)
        F = out
