"""subjects.interpolation: numpy's interpolation rule in compiled kernels, against np.interp."""

from __future__ import annotations

import numpy as np
import pytest

from subjects.fatigue import capacity_at_samples
from subjects.interpolation import interp_columns


@pytest.mark.parametrize("knots", [1, 2, 7, 400])
def test_interp_columns_is_np_interp_per_column(knots):
    """Times before, on and between the knots and after them, a NaN value and infinite slopes:
    np.interp's numbers column by column."""
    rng = np.random.default_rng(knots)
    t_in = np.cumsum(rng.uniform(0.01, 0.2, knots))
    values = rng.normal(size=(knots, 6))
    if knots > 2:
        values[1, 2] = np.nan
        values[2, 3] = np.inf
        values[3, 3] = np.inf
    t_out = np.sort(np.concatenate([rng.uniform(t_in[0] - 0.5, t_in[-1] + 0.5, 3000), t_in]))
    out = np.empty((t_out.size, 6))
    interp_columns(t_out, t_in, values, out)
    for c in range(6):
        assert out[:, c].tobytes() == np.interp(t_out, t_in, values[:, c]).tobytes(), c


def test_capacity_at_samples_is_the_stack_of_np_interp():
    """capacity_at_samples interpolates the compartments in one pass: the numbers of stacking
    np.interp of each compartment, as it did."""
    rng = np.random.default_rng(3)
    steps = np.clip(1.0 - np.cumsum(rng.uniform(0, 0.01, (130, 6)), axis=0), 0.0, 1.0)
    for n in (1, 999, 2600, 3000):
        t = np.arange(n) / 200.0
        ref = np.stack([np.interp(t, np.arange(130) * 0.1, steps[:, i]) for i in range(6)], axis=1)
        assert capacity_at_samples(steps, n, 200.0, 0.1).tobytes() == ref.tobytes()
