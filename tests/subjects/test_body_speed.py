"""The faster kernels of the bodies and the recruitment against the formulas they replace.

Each reference below is the code as it was before the speed-up (kept here, compiled the same way);
the replacements must give the same numbers bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from subjects import body_rajagopal as br
from subjects import recruitment as rec
from subjects.bodies import make_body
from subjects.body import Body
from subjects.cohort import make_subject, subject_streams
from subjects.leg import SeatSupport
from subjects.movement import set_movement
from subjects.response import cocontraction_factors

SUBJECT = make_subject(3, 7)

# ----------------------------------------------------------------------------------------------
# The references (the previous code)


@njit
def _ref_curve_at(x0, dx, y, slope, i, v):
    p = y.shape[1]
    seg = int(np.floor((v - x0) / dx))
    seg = min(max(seg, 0), p - 2)
    return y[i, seg] + (v - (x0 + seg * dx)) * slope[i, seg]


@njit
def _ref_residual(fp, ft, i, L, l_opt, l_ts, width, along):
    lf = np.hypot(along, width)
    passive = max(_ref_curve_at(fp[0], fp[1], fp[2], fp[3], i, lf / l_opt), 0.0) * along / lf
    return passive - max(_ref_curve_at(ft[0], ft[1], ft[2], ft[3], i, (L - along) / l_ts), 0.0)


@njit
def _ref_equilibrium_kernel(L, l_opt, l_ts, width, floor, fp, ft, l_f, cos_a):
    T, n = L.shape
    for t in range(T):
        for i in range(n):
            hi = max(L[t, i] - l_ts[i], floor[i])
            along = hi
            if _ref_residual(fp, ft, i, L[t, i], l_opt[i], l_ts[i], width[i], hi) > 0.0:
                a = max(L[t, i] - 1.1 * l_ts[i], floor[i])
                b = hi
                for _ in range(30):
                    mid = 0.5 * (a + b)
                    if _ref_residual(fp, ft, i, L[t, i], l_opt[i], l_ts[i], width[i], mid) > 0.0:
                        b = mid
                    else:
                        a = mid
                along = 0.5 * (a + b)
            lf = np.hypot(along, width[i])
            l_f[t, i] = lf
            cos_a[t, i] = along / lf


@njit
def _ref_forces_kernel(lnorm, vnorm, cos_a, F0, fl, fv, fp, active, passive):
    T, n = lnorm.shape
    for t in range(T):
        for i in range(n):
            a = F0[i] * _ref_curve_at(fl[0], fl[1], fl[2], fl[3], i, lnorm[t, i]) * max(_ref_curve_at(fv[0], fv[1], fv[2], fv[3], i, vnorm[t, i]), 0.0) * cos_a[t, i]
            active[t, i] = max(a, 1e-6 * F0[i])
            passive[t, i] = F0[i] * max(_ref_curve_at(fp[0], fp[1], fp[2], fp[3], i, lnorm[t, i]), 0.0) * cos_a[t, i]


@njit
def _ref_hypot_many(x, y, out):
    for k in range(x.shape[0]):
        out[k] = np.hypot(x[k], y[k])


@njit
def _hypot_many(x, y, out):
    for k in range(x.shape[0]):
        out[k] = br.hypot(x[k], y[k])


@njit
def _curves_many(x0, dx, y, slope, i, v, out_ref, out_fast):
    for k in range(v.shape[0]):
        out_ref[k] = _ref_curve_at(x0, dx, y, slope, i, v[k])
        out_fast[k] = br._curve_at_fast(x0, dx, y, slope, i, v[k])


def _library_hypot_is_glibcs() -> bool:
    """Whether this platform's hypot is glibc's (2.35 and later), the algorithm ``br.hypot`` inlines:
    only then can the previous code (np.hypot) and the new one agree bit for bit."""
    rng = np.random.default_rng(99)
    x, y = np.exp(rng.uniform(-30, 30, 20_000)), np.exp(rng.uniform(-30, 30, 20_000))
    ref, fast = np.empty_like(x), np.empty_like(x)
    _ref_hypot_many(x, y, ref)
    _hypot_many(x, y, fast)
    return ref.tobytes() == fast.tobytes()


GLIBC_HYPOT = _library_hypot_is_glibcs()
needs_glibc_hypot = pytest.mark.skipif(not GLIBC_HYPOT, reason="this platform's hypot is not glibc's algorithm (the inlined one "
                                       "then differs from np.hypot in the last bit for some inputs)")

# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def body():
    return make_body(SUBJECT, "rajagopal2023")


@pytest.fixture(scope="module")
def movement():
    return set_movement(SUBJECT, subject_streams(3, SUBJECT.id)["movement"], 2)


def _bits_equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@needs_glibc_hypot
def test_inlined_hypot_is_the_library_hypot_bit_for_bit():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(0, 1, 200_000), np.exp(rng.uniform(-700, 700, 50_000)), rng.normal(0, 1e-3, 50_000),
                        [0.0, -0.0, 1e-320, 5e-324, 1e308, np.inf, -np.inf, np.nan, 3.0, 0.0, 2.0**-511, 2.0**511]])
    y = np.concatenate([rng.uniform(0, 1, 200_000), np.exp(rng.uniform(-700, 700, 50_000)), rng.normal(0, 0.05, 50_000),
                        [0.0, 0.0, 1e-320, 0.0, 1e308, 1.0, np.nan, 1.0, 4.0, -2.0, 2.0**-511, 2.0**511]])
    ref, fast = np.empty_like(x), np.empty_like(x)
    _ref_hypot_many(x, y, ref)
    _hypot_many(x, y, fast)
    assert _bits_equal(ref, fast)


def test_truncating_curve_lookup_equals_the_floor_lookup(body):
    for curve in (*body._curves, body._tendon_curve):
        x0, dx, y, slope = br._curve_arrays(curve)
        lo, hi = x0 - 0.5, x0 + dx * y.shape[1] + 0.5
        v = np.concatenate([np.random.default_rng(1).uniform(lo, hi, 20_000), x0 + dx * np.arange(-3, y.shape[1] + 3)])
        for i in (0, 17, 39):
            a, b = np.empty_like(v), np.empty_like(v)
            _curves_many(x0, dx, y, slope, i, v, a, b)
            assert _bits_equal(a, b)


@needs_glibc_hypot
def test_lockstep_equilibrium_equals_the_per_element_bisection(body, movement):
    t = body.table
    L = t.mtu_length_m(movement.hip_flexion_deg, movement.knee_flexion_deg, movement.ankle_dorsiflexion_deg) * body.length_scale
    # Real trajectories, and lengths from slack to 12 % beyond the tendon's slack length.
    rng = np.random.default_rng(2)
    L = np.concatenate([L, L[:500] * rng.uniform(0.7, 1.12, (500, 1))])
    L = np.ascontiguousarray(L)
    l_opt = body.optimal_fiber_length_m
    width = l_opt * np.sin(t.pennation_at_optimal_rad)
    args = (L, l_opt, body.tendon_slack_length_m, width, br._MIN_ALONG_FRACTION * l_opt, br._curve_arrays(body._curves[2]),
            br._curve_arrays(body._tendon_curve))
    ref = np.empty_like(L), np.empty_like(L)
    _ref_equilibrium_kernel(*args, *ref)
    new = np.empty_like(L), np.empty_like(L)
    br._equilibrium_kernel(*args, *new)
    assert _bits_equal(ref[0], new[0]) and _bits_equal(ref[1], new[1])
    # Both branches are exercised: stretched (bisected) and slack muscles.
    rigid = np.maximum(L - body.tendon_slack_length_m, br._MIN_ALONG_FRACTION * l_opt)
    stretched = new[0] * new[1] < rigid - 1e-9
    assert stretched.mean() > 0.1 and (~stretched).mean() > 0.1


def test_forces_kernel_equals_the_previous_one(body):
    rng = np.random.default_rng(3)
    lnorm = rng.uniform(0.3, 1.9, (400, 40))
    vnorm = rng.uniform(-1.3, 1.3, (400, 40))
    cos_a = rng.uniform(0.8, 1.0, (400, 40))
    fl, fv, fp = (br._curve_arrays(c) for c in body._curves)
    out_ref = np.empty_like(lnorm), np.empty_like(lnorm)
    out_new = np.empty_like(lnorm), np.empty_like(lnorm)
    _ref_forces_kernel(lnorm, vnorm, cos_a, body.max_isometric_force_N, fl, fv, fp, *out_ref)
    br._forces_kernel(lnorm, vnorm, cos_a, body.max_isometric_force_N, fl, fv, fp, *out_new)
    assert _bits_equal(out_ref[0], out_new[0]) and _bits_equal(out_ref[1], out_new[1])


def test_scaled_interpolation_equals_interpolation_times_scale():
    rng = np.random.default_rng(4)
    values = rng.normal(size=(31, 5, 40))
    at = np.unique(np.r_[np.arange(0, 151, 5), 150])
    scale = rng.uniform(0.8, 1.2, 40)
    assert _bits_equal(br._interpolate_rows(values, at, 151, scale), br._interpolate_rows(values, at, 151) * scale)
    every = np.arange(31)
    assert _bits_equal(br._interpolate_rows(values, every, 31, scale), values * scale)


@pytest.mark.parametrize("body_name,support", [("rajagopal2023", "planner"), ("rajagopal2023", "contact"), ("nine-muscle", "planner")])
def test_recruit_residual_is_the_solution_residual(body_name, support, movement):
    """The residual the body reports (taken from the solver now) equals M x - b computed afresh."""
    body = make_body(SUBJECT, body_name, support=support, planner_support=SeatSupport(carries_leg_weight=True, device_hip_support=0.0))
    m = movement
    dev = np.zeros((m.n_samples, 3))
    dev[:, 1] = 30.0 + 0.2 * (m.knee_flexion_deg - 45.0)
    dev[:, 0] = np.where(np.arange(m.n_samples) % 400 < 200, 4.0, -30.0)
    factors = cocontraction_factors(SUBJECT, subject_streams(3, SUBJECT.id)["cocontraction"], m.cycle_index)
    geo = body.geometry(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, fs_hz=200.0)
    demand, _ = body.demand(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, dev)
    cap = np.ones_like(geo.max_active_force_N)
    floors = factors if body_name == "rajagopal2023" else None  # the nine-muscle body adds its pattern after the solve
    forces, x, feasible, moments, res = Body._recruit(body, geo, demand, cap, floors)
    M, b, lower, ineq = body.recruitment_problem(geo, demand, cap, floors)
    full = np.empty_like(b)
    full[:, [1, 2, 3, 4, 0]] = np.einsum("tji,ti->tj", M, x) - b
    if ineq:
        full[:, 0] = np.maximum(full[:, 0], 0.0)
    assert _bits_equal(res, full[:, [0, 3, 4]])


# ----------------------------------------------------------------------------------------------
# The solver: the previous kernel (allocating its work arrays per sample) as the reference


@njit
def _ref_dual_value(M, b, lo, hi, lam, kk, mu, v):
    n = M.shape[1]
    for i in range(n):
        s = 0.0
        for j in range(kk):
            s += M[j, i] * lam[j]
        v[i] = s
    psi = 0.0
    for i in range(n):
        c = min(max(v[i], lo[i]), hi[i])
        psi += c * (v[i] - 0.5 * c)
    d = 0.0
    for j in range(kk):
        d += lam[j] * b[j] - 0.5 * mu[j] * lam[j] * lam[j]
    return d - psi


@njit
def _ref_chol_solve(H, r, kk, d):
    L = np.zeros((kk, kk))
    for j in range(kk):
        s = H[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, kk):
            s = H[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / L[j, j]
    y = np.zeros(kk)
    for i in range(kk):
        s = r[i]
        for p in range(i):
            s -= L[i, p] * y[p]
        y[i] = s / L[i, i]
    for i in range(kk - 1, -1, -1):
        s = y[i]
        for p in range(i + 1, kk):
            s -= L[p, i] * d[p]
        d[i] = s / L[i, i]
    return True


@njit
def _ref_newton_one(M, b, lo, hi, lam, kk, elastic, x, max_iter, rel_tol):
    n = M.shape[1]
    scale = 0.0
    bmax = 0.0
    for j in range(kk):
        for i in range(n):
            scale += M[j, i] * M[j, i]
        bmax = max(bmax, abs(b[j]))
    scale = scale / kk + 1e-300
    mu = np.empty(kk)
    for j in range(kk):
        mu[j] = elastic[j] * scale
    ridge = 1e-13 * scale
    tol = rel_tol * (1.0 + bmax)
    v = np.empty(n)
    v_new = np.empty(n)
    r = np.empty(kk)
    d = np.empty(kk)
    lam_new = np.empty(kk)
    H = np.empty((kk, kk))
    D = _ref_dual_value(M, b, lo, hi, lam, kk, mu, v)
    for it in range(max_iter + 1):
        for i in range(n):
            x[i] = min(max(v[i], lo[i]), hi[i])
        rmax = 0.0
        for j in range(kk):
            s = b[j] - mu[j] * lam[j]
            for i in range(n):
                s -= M[j, i] * x[i]
            r[j] = s
            rmax = max(rmax, abs(s))
        if rmax <= tol:
            return True, it
        if it == max_iter:
            break
        for j in range(kk):
            for q in range(j + 1):
                H[j, q] = 0.0
        for i in range(n):
            if lo[i] < v[i] < hi[i]:
                for j in range(kk):
                    mj = M[j, i]
                    if mj != 0.0:
                        for q in range(j + 1):
                            H[j, q] += mj * M[q, i]
        for j in range(kk):
            H[j, j] += ridge + mu[j]
            for q in range(j):
                H[q, j] = H[j, q]
        if not _ref_chol_solve(H, r, kk, d):
            return False, it
        slope = 0.0
        for j in range(kk):
            slope += r[j] * d[j]
        t = 1.0
        accepted = False
        D_new = D
        for _ in range(50):
            for j in range(kk):
                lam_new[j] = lam[j] + t * d[j]
            D_new = _ref_dual_value(M, b, lo, hi, lam_new, kk, mu, v_new)
            if D_new >= D + 1e-4 * t * slope - 1e-14 * (1.0 + abs(D)):
                accepted = True
                break
            t *= 0.5
        if not accepted:
            return False, it
        for j in range(kk):
            lam[j] = lam_new[j]
        for i in range(n):
            v[i] = v_new[i]
        D = D_new
    return False, max_iter


@njit
def _ref_solve_batch(M, b, lo, hi, k_eq, has_ineq, x_out, lam_out, ok_out, active_out):
    N, k, n = M.shape
    lam = np.zeros(k)
    lam_prev = np.zeros(k)
    x = np.empty(n)
    hard = np.zeros(k)
    loose = np.full(k, 1e-3)
    total = 0
    prev_infeasible = False
    for t in range(N):
        conv = False
        active = False
        kk = k_eq
        for stage in range(2):
            weights = hard if stage == 0 else loose
            for j in range(k):
                lam[j] = lam_prev[j]
            lam[k_eq:] = 0.0
            budget = (60 // 4 if prev_infeasible else 60) if stage == 0 else 4 * 60
            conv, it = _ref_newton_one(M[t], b[t], lo[t], hi[t], lam, k_eq, weights, x, budget, 1e-10 if stage == 0 else 1e-7)
            total += it
            if not conv and stage == 0 and not prev_infeasible:
                lam[:] = 0.0
                conv, it = _ref_newton_one(M[t], b[t], lo[t], hi[t], lam, k_eq, weights, x, 60, 1e-10)
                total += it
            kk = k_eq
            active = False
            if conv and has_ineq:
                s = 0.0
                for i in range(n):
                    s += M[t, k_eq, i] * x[i]
                hmax = 0.0
                for j in range(k):
                    hmax = max(hmax, abs(b[t, j]))
                if s > b[t, k_eq] + 1e-10 * (1.0 + hmax):
                    active = True
                    kk = k
                    lam[k_eq] = lam_prev[k_eq]
                    conv, it = _ref_newton_one(M[t], b[t], lo[t], hi[t], lam, k, weights, x, 60, 1e-10)
                    total += it
                    if not conv:
                        lam[:] = 0.0
                        conv, it = _ref_newton_one(M[t], b[t], lo[t], hi[t], lam, k, weights, x, 60, 1e-10)
                        total += it
            if conv and stage == 0:
                break
        prev_infeasible = not (conv and stage == 0)
        ok_out[t] = conv
        active_out[t] = active
        for i in range(n):
            x_out[t, i] = x[i]
        for j in range(k):
            lam_out[t, j] = lam[j] if j < kk else 0.0
            if conv and stage == 0:
                lam_prev[j] = lam_out[t, j]
    return total


def _batch(kernel, M, b, lo, hi, inequality):
    N, k, n = M.shape
    out = np.empty((N, n)), np.empty((N, k)), np.empty(N, np.bool_), np.zeros(N, np.bool_)
    iters = kernel(M, b, lo, hi, k - 1 if inequality else k, inequality, *out)
    return (iters, *out)


@pytest.mark.parametrize("inequality", [False, True])
def test_solver_with_preallocated_work_equals_the_previous_solver(inequality):
    rng = np.random.default_rng(5)
    N, k, n = 600, 5, 40
    base = rng.normal(0.0, 0.03, (k, n)) * (rng.uniform(size=(k, n)) < 0.5)
    M = np.ascontiguousarray((base + np.cumsum(rng.normal(0.0, 5e-4, (N, k, n)), axis=0) * (base != 0)) * rng.uniform(200.0, 3000.0, n))
    b = np.einsum("tji,ti->tj", M, rng.uniform(0.0, 0.6, (N, n)))
    b[::37] *= 40.0  # some demands the muscles cannot meet: the elastic stage
    if inequality:
        b[:, -1] -= np.where(np.arange(N) % 2 == 0, 30.0, -30.0)
    lo = np.ascontiguousarray(np.where(rng.uniform(size=(N, n)) < 0.2, 0.05, 0.0))
    hi = np.ones((N, n))
    ref = _batch(_ref_solve_batch, M, b, lo, hi, inequality)
    new = _batch(rec._solve_batch, M, b, lo, hi, inequality)
    assert ref[0] == new[0]
    unmet = np.abs(np.einsum("tji,ti->tj", M, ref[1]) - b)[:, : (k - 1 if inequality else k)].max(axis=1) > 1e-3
    assert unmet.any() and not unmet.all()  # feasible samples and the elastic stage
    if inequality:
        assert ref[4].any() and not ref[4].all()
    for a, c in zip(ref[1:], new[1:]):
        assert _bits_equal(a, c)


@pytest.mark.parametrize("inequality", [False, True])
def test_all_zero_rows_are_left_out_with_the_same_result(inequality):
    """A body without hip adduction and rotation (the nine-muscle model) has two all-zero rows; the
    solver leaves them out and the result is the full problem's, bit for bit."""
    rng = np.random.default_rng(6)
    N, k, n = 500, 5, 9
    M = np.cumsum(rng.normal(0.0, 0.5, (N, k, n)), axis=0) + rng.normal(0.0, 20.0, (k, n))
    M[:, :2] = 0.0
    M = np.ascontiguousarray(M)
    b = np.einsum("tji,ti->tj", M, rng.uniform(0.0, 0.5, (N, n)))
    if inequality:
        b[:, -1] -= np.where(np.arange(N) % 2 == 0, 3.0, -3.0)
    lo = np.zeros((N, n))
    ref = _batch(_ref_solve_batch, M, b, lo, np.ones((N, n)), inequality)
    new = rec.solve_recruitment(M, b, inequality=inequality)
    assert ref[0] == new.iterations
    assert _bits_equal(ref[1], new.activation) and _bits_equal(ref[2], new.multipliers)
    assert _bits_equal(ref[4], new.inequality_active)
    assert (new.multipliers[:, :2] == 0.0).all()


def test_recruitment_result_equals_the_previous_wrapper():
    """solve_recruitment's checks and feasibility flags as the previous wrapper computed them."""
    rng = np.random.default_rng(7)
    N, k, n = 300, 5, 40
    M = np.ascontiguousarray(rng.normal(0.0, 30.0, (N, k, n)))
    b = np.einsum("tji,ti->tj", M, rng.uniform(0.0, 0.5, (N, n)))
    b[::9] *= 30.0
    lower = np.where(rng.uniform(size=(N, n)) < 0.1, 0.02, 0.0)
    r = rec.solve_recruitment(M, b, lower)
    out = _batch(_ref_solve_batch, M, b, np.ascontiguousarray(lower), np.ones((N, n)), False)
    res = np.einsum("tji,ti->tj", M, out[1]) - b
    feasible = out[3] & (np.abs(res).max(axis=1) <= rec.FEASIBLE_TOL * (1.0 + np.abs(b).max(axis=1)))
    assert _bits_equal(r.activation, out[1]) and _bits_equal(r.residual, res) and _bits_equal(r.feasible, feasible)
    assert not feasible.all() and feasible.any()
    with pytest.raises(Exception, match="finite"):
        rec.solve_recruitment(np.where(np.arange(n) == 3, np.nan, M), b)
    with pytest.raises(Exception, match="lower bound"):
        rec.solve_recruitment(M, b, np.full(n, 1.5))


# ----------------------------------------------------------------------------------------------
# The nine-muscle body: geometry rows, the co-contraction pattern and its level, as they were


def _previous_pattern(model, A, f_max_N):
    """subjects.response.cocontraction_pattern as it was (array expressions on TABLE III rows)."""
    idx = model.muscle_index
    il, gl, hs, bf, rf, vi = (idx(m) for m in ("iliopsoas", "gluteus", "hamstrings", "biceps_femoris_sh", "rectus_femoris", "vastus_intermedius"))
    fmax = np.broadcast_to(np.asarray(f_max_N, float), (A.shape[0], A.shape[2]))
    n = np.zeros((A.shape[0], A.shape[2]))
    n[:, hs] = fmax[:, hs]
    n[:, bf] = fmax[:, bf]
    knee_flex = A[:, 1, hs] * n[:, hs] + A[:, 1, bf] * n[:, bf]
    quad_per_activation = -(A[:, 1, rf] * fmax[:, rf] + A[:, 1, vi] * fmax[:, vi])
    with np.errstate(divide="ignore", invalid="ignore"):
        a_quad = knee_flex / quad_per_activation
        n[:, rf] = a_quad * fmax[:, rf]
        n[:, vi] = a_quad * fmax[:, vi]
        hip = A[:, 0, hs] * n[:, hs] + A[:, 0, rf] * n[:, rf]
        n[:, il] = np.where(hip > 0, hip / -A[:, 0, il], 0.0)
        n[:, gl] = np.where(hip < 0, -hip / A[:, 0, gl], 0.0)
    return n


def _previous_nine_muscle_recruit(body, geo, demand, cap, factor):
    forces, x, feas, moments, res = Body._recruit(body, geo, demand, cap, None)
    model = body.subject.model
    A3 = np.stack([-geo.moment_arms_m[:, 0], geo.moment_arms_m[:, 3], -geo.moment_arms_m[:, 4]], axis=1)
    f_avail = cap * geo.max_active_force_N
    c = body.subject.cocontraction
    knee_ext = [model.muscle_index("rectus_femoris"), model.muscle_index("vastus_intermedius")]
    agonist = forces[:, knee_ext].sum(axis=1) / f_avail[:, knee_ext].sum(axis=1)
    level = (c.base_activation + c.gain * agonist) * factor
    pattern = _previous_pattern(model, A3, f_avail)
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(pattern > 0, (f_avail - forces) / pattern, np.inf).min(axis=1)
    level = np.clip(np.minimum(level, room), 0.0, None)
    forces = forces + level[:, None] * pattern
    return forces, forces / f_avail, feas, moments, res


def test_cocontraction_pattern_equals_the_previous_expressions():
    from subjects.response import cocontraction_pattern

    rng = np.random.default_rng(8)
    model = SUBJECT.model
    A = rng.normal(0.0, 0.04, (600, 3, 9))
    A[:20, 1] = 0.0  # zero divisors: inf and NaN as numpy gives them
    A[20:40, 0] = 0.0
    for fmax in (model.f_max_N, model.f_max_N * rng.uniform(0.2, 1.0, (600, 9))):
        assert _bits_equal(cocontraction_pattern(model, A, fmax), _previous_pattern(model, A, fmax))


def test_nine_muscle_geometry_and_recruitment_equal_the_previous_code(movement):
    body = make_body(SUBJECT, "nine-muscle")
    m = movement
    from subjects.moment_arms import moment_arms

    geo = body.geometry(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, fs_hz=200.0)
    A3 = moment_arms(SUBJECT.model, m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg)
    A = np.zeros((m.n_samples, 5, 9))
    A[:, 0], A[:, 3], A[:, 4] = -A3[:, 0], A3[:, 1], -A3[:, 2]
    assert _bits_equal(geo.moment_arms_m, A)
    dev = np.zeros((m.n_samples, 3))
    dev[:, 1] = 30.0 + 0.8 * (m.knee_flexion_deg - 45.0)
    demand, _ = body.demand(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, dev)
    factors = cocontraction_factors(SUBJECT, subject_streams(3, SUBJECT.id)["cocontraction"], m.cycle_index)
    rng = np.random.default_rng(2)
    for cap in (np.ones_like(geo.max_active_force_N), rng.uniform(0.05, 1.0, geo.max_active_force_N.shape)):
        new = body._recruit(geo, demand, cap, factors)
        old = _previous_nine_muscle_recruit(body, geo, demand, cap, factors)
        for a, b in zip(new, old):
            assert _bits_equal(a, b)


@pytest.mark.parametrize("scale", [1.0, 1.07])
def test_nine_muscle_geometry_from_the_terms_equals_moment_arms_in_opensim_rows(scale, movement):
    """NineMuscleBody.geometry writes TABLE III's terms straight into the OpenSim rows: the numbers
    of moment_arms (scaled where the scale is not 1) with its rows moved and signed as before."""
    import dataclasses

    from subjects.moment_arms import moment_arms

    subject = dataclasses.replace(SUBJECT, model=SUBJECT.model.replace(moment_arm_scale=scale))
    body = make_body(subject, "nine-muscle")
    m = movement
    A3 = moment_arms(subject.model, m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg)
    ref = np.empty((A3.shape[0], 5, A3.shape[2]))
    ref[:, 0], ref[:, 1], ref[:, 2], ref[:, 3], ref[:, 4] = -A3[:, 0], 0.0, 0.0, A3[:, 1], -A3[:, 2]
    got = body.geometry(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg).moment_arms_m
    assert _bits_equal(got, ref)


@pytest.mark.parametrize("support", ["planner", "contact", "none"])
def test_nine_muscle_recruitment_without_its_zero_rows_is_the_full_one(support, movement):
    """The nine-muscle geometry marks hip adduction and rotation as rows without moment arms: the
    recruitment that leaves them out unassembled (Body._solve_given_rows) gives the full problem's
    numbers, bit for bit."""
    import dataclasses

    body = make_body(SUBJECT, "nine-muscle", support=support)
    m = movement
    dev = np.zeros((m.n_samples, 3))
    dev[:, 1] = 30.0 + 0.2 * (m.knee_flexion_deg - 45.0)
    dev[:, 0] = np.where(np.arange(m.n_samples) % 400 < 200, 4.0, -30.0)
    geo = body.geometry(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, fs_hz=200.0)
    assert geo.zero_coordinates == (1, 2)
    demand, _ = body.demand(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, dev)
    cap = np.full_like(geo.max_active_force_N, 0.6)
    got = Body._recruit(body, geo, demand, cap, None)
    want = Body._recruit(body, dataclasses.replace(geo, zero_coordinates=()), demand, cap, None)
    for a, b in zip(got, want):
        assert _bits_equal(a, b)
