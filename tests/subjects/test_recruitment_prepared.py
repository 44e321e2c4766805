"""Moments per activation prepared once (subjects.recruitment.prepare_moments) solve exactly as M itself."""

from __future__ import annotations

import numpy as np
import pytest

from subjects.errors import IsotonicError
from subjects.recruitment import prepare_moments, solve_recruitment


def _problem(rng, N=300, k=5, n=12, zero_rows=(1, 2)):
    M = rng.normal(0.0, 30.0, (N, k, n)) * (rng.uniform(size=(1, 1, n)) > 0.2)
    M[:, list(zero_rows), :] = 0.0
    b = rng.normal(0.0, 20.0, (N, k))
    b[:, list(zero_rows)] = 0.0
    b[N // 3: N // 2] *= 40.0  # demands the muscles cannot meet: the elastic path
    return M, b


@pytest.mark.parametrize("inequality", [False, True])
@pytest.mark.parametrize("zero_rows", [(), (1, 2), (4,)])
def test_prepared_moments_give_the_same_bits(inequality, zero_rows):
    rng = np.random.default_rng(len(zero_rows) + 3 * inequality)
    M, b = _problem(rng, zero_rows=zero_rows)
    prepared = prepare_moments(M)
    for demand in (b, b * 0.5, np.where(np.arange(5) == 1, 3.0, b)):  # the second: a "zero" row that is not
        want = solve_recruitment(M, demand, inequality=inequality)
        for _ in range(2):  # the kept-rows copy is cached after the first solve
            got = solve_recruitment(prepared, demand, inequality=inequality)
            for field in ("activation", "multipliers", "feasible", "residual", "inequality_active"):
                assert getattr(got, field).tobytes() == getattr(want, field).tobytes(), field
            assert got.iterations == want.iterations


def test_prepared_moments_refuse_what_the_solver_refuses():
    rng = np.random.default_rng(9)
    M, b = _problem(rng)
    bad = M.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(IsotonicError, match="finite"):
        prepare_moments(bad)
    with pytest.raises(IsotonicError, match="shape"):
        prepare_moments(M[0])
    b_bad = b.copy()
    b_bad[5, 3] = np.inf
    with pytest.raises(IsotonicError, match="finite"):
        solve_recruitment(prepare_moments(M), b_bad)


@pytest.mark.parametrize("inequality", [False, True])
@pytest.mark.parametrize("zero_rows", [(), (0, 1), (1, 2), (4,)])
def test_given_rows_give_the_same_bits(inequality, zero_rows):
    """solve_recruitment_rows on only the rows of M that are not zero everywhere: the result of
    solving M itself, a demand on a row without moments (the full problem then) included; and the
    residual from the kept rows is M x - b computed afresh."""
    from subjects.recruitment import solve_recruitment_rows

    rng = np.random.default_rng(len(zero_rows) + 5 * inequality)
    M, b = _problem(rng, zero_rows=zero_rows)
    rows = [j for j in range(5) if j not in zero_rows]
    for demand in (b, np.where(np.arange(5) == (zero_rows or (0,))[0], 3.0, b)):
        want = solve_recruitment(M, demand, inequality=inequality)
        got = solve_recruitment_rows(M[:, rows], rows, 5, demand, inequality=inequality)
        for field in ("activation", "multipliers", "feasible", "residual", "inequality_active"):
            assert getattr(got, field).tobytes() == getattr(want, field).tobytes(), field
        assert got.iterations == want.iterations
        fresh = np.einsum("tji,ti->tj", M, want.activation) - demand
        if inequality:
            fresh[:, -1] = np.where(want.inequality_active, fresh[:, -1], np.maximum(fresh[:, -1], 0.0))
        assert want.residual.tobytes() == fresh.tobytes()
    with pytest.raises(IsotonicError, match="shape"):
        solve_recruitment_rows(M[:, rows], rows[::-1], 5, b)
