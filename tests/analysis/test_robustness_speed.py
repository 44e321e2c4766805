"""The robustness evaluation's shortcuts give the numbers of the plain computation, bit for bit.

Each shortcut of :mod:`analysis.robustness` (shared fixed recruitment problem, the adaptive
repetitions' lean response, one reduction for many RMSDs, one linspace for the fine grid, a body
re-seated instead of rebuilt) is compared with the computation it replaces, array bytes equal.
"""

from __future__ import annotations

import numpy as np
import pytest

from analysis.robustness import _fine_grid, _QuasiStatic, _REFINE, _rmsd, _rmsd_rows


@pytest.fixture(scope="module")
def subject():
    from subjects.cohort import make_subject

    return make_subject(2014, 3)


def _sweep():
    knee = np.arange(90.0, 44.9, -0.5)  # flexed -> extended, the plan's 0.5 deg grid
    per_N = np.stack([0.02 + 0.001 * np.cos(np.radians(knee)), -0.3 - 0.05 * np.sin(np.radians(knee)), np.zeros(knee.size)], axis=1)
    F = np.stack([np.full(knee.size, -250.0), np.linspace(-100.0, -400.0, knee.size), np.full(knee.size, -900.0)])
    return knee, per_N, F


def _plain(body, knee, per_N, F, hip=90.0, ankle=0.0):
    """The quasi-static response as computed before the shortcuts: demand with its own gravity, the
    generic recruitment on the tiled geometry, the body's own response."""
    qs = _QuasiStatic(body, knee, per_N, hip, ankle)
    P, M = F.shape
    geo = qs.geo
    tile = lambda a: np.tile(a, (P,) + (1,) * (a.ndim - 1))  # noqa: E731
    tiled = type(geo)(moment_arms_m=tile(geo.moment_arms_m), max_active_force_N=tile(geo.max_active_force_N),
                      passive_force_N=tile(geo.passive_force_N), clipped_samples=geo.clipped_samples * P)
    demand, pressed = body.demand(np.tile(np.full(M, hip), P), np.tile(knee, P), np.tile(np.full(M, ankle), P), tile(per_N) * F.reshape(-1)[:, None])
    T = P * M
    forces, activation, feasible, moments, residual = body._recruit(tiled, demand, np.ones((T, len(body.muscles))), None)
    return body._response(forces, activation, feasible, moments, residual, demand, pressed, np.ones((T, 6)), 1e-3, tiled.clipped_samples)


@pytest.mark.parametrize("name", ["nine-muscle", "rajagopal2023"])
def test_quasi_static_responses_equal_the_plain_computation(subject, name):
    import dataclasses

    from subjects.bodies import make_body

    knee, per_N, F = _sweep()
    first = None
    base = make_body(subject, name, support="planner", fatigue=False)
    for rule in ("planner", "contact", "none"):
        body = base.with_support(rule)
        qs = _QuasiStatic(body, knee, per_N, 90.0, 0.0, first)
        first = first or qs
        ref = _plain(make_body(subject, name, support=rule, fatigue=False), knee, per_N, F)
        for _ in range(2):  # the second call reads the cached fixed problem
            got = qs(F)
            for f in dataclasses.fields(ref):
                a, b = getattr(got, f.name), getattr(ref, f.name)
                if isinstance(b, np.ndarray):
                    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (rule, f.name)
                else:
                    assert a == b, (rule, f.name)
            lean = qs(F[:2], drive_only=True)
            ref2 = _plain(make_body(subject, name, support=rule, fatigue=False), knee, per_N, F[:2])
            for field in ("rf_force_N", "feasible", "target_excitation", "crosstalk_excitation"):
                assert getattr(lean, field).tobytes() == getattr(ref2, field).tobytes(), (rule, field)


def test_with_support_is_the_body_built_for_that_rule(subject):
    from subjects.bodies import make_body
    from subjects.errors import IsotonicError

    base = make_body(subject, "rajagopal2023", support="planner", fatigue=False)
    other = base.with_support("contact")
    assert other.support == "contact" and base.support == "planner"
    built = make_body(subject, "rajagopal2023", support="contact", fatigue=False)
    np.testing.assert_array_equal(other.max_isometric_force_N, built.max_isometric_force_N)
    with pytest.raises(IsotonicError, match="support rule"):
        base.with_support("hammock")


def test_rmsd_rows_equals_rmsd_row_by_row():
    rng = np.random.default_rng(0)
    for M in (2, 7, 8, 9, 91, 128, 129, 181, 257):
        X = rng.normal(300.0, 50.0, (12, M)) * rng.uniform(0.1, 10.0)
        stack = rng.normal(-200.0, 80.0, (10, 6, M))
        for view in (X, X[:, ::-1], np.ascontiguousarray(X[:, ::-1]), X[3:7]):
            r, m = _rmsd_rows(view)
            assert [float(v) for v in r] == [_rmsd(row) for row in view]
            assert [float(v) for v in m] == [float(np.mean(row)) for row in view]
        sub = stack[:, 2:5]
        r, _ = _rmsd_rows(sub)
        assert all(float(r[i, j]) == _rmsd(sub[i, j]) for i in range(10) for j in range(3))


def test_fine_grid_is_linspace_interval_by_interval():
    rng = np.random.default_rng(1)
    cases = [np.arange(45.0, 90.1, 0.5), np.arange(90.0, 44.9, -0.5), np.sort(rng.uniform(0.0, 120.0, 50)),
             np.array([10.0, 10.0, 12.5, 30.0]), np.array([42.0])]
    for knee in cases:
        want = (np.concatenate([np.linspace(knee[i], knee[i + 1], _REFINE, endpoint=False) for i in range(knee.size - 1)] + [knee[-1:]])
                if knee.size > 1 else knee)
        assert _fine_grid(knee).tobytes() == want.tobytes()
