"""Static optimisation over n muscles and k joint rows, batched over samples.

    minimise   1/2 sum_i x_i^2
    subject to M x = b          (k_eq equality rows)
               m x <= h         (at most one inequality row, e.g. a seat that only pushes)
               lo_i <= x_i <= hi_i

``x`` is the muscles' activation, ``M[j, i]`` the moment about joint row j of muscle i per unit of
activation (moment arm times the force one unit of activation gives, N m) and ``b`` what the
activations must produce once the passive forces are counted. This is eq. (6)-(7) of the paper with
r = 2 (minimum sum of squared activations; Crowninshield & Brand 1981 for the criterion), for any
number of muscles and rows, with per-muscle lower bounds (co-contraction floors).

Method
------
The Lagrange dual has k unknowns: ``x(lambda) = clip(M^T lambda, lo, hi)``, and the dual function
``D(lambda) = lambda.b - sum_i psi_i((M^T lambda)_i)`` is concave and piecewise quadratic (psi_i the
convex conjugate of x^2/2 on [lo_i, hi_i]). A semismooth Newton step solves a k x k system with the
Gram matrix of the free muscles; a backtracking line search on D makes it globally convergent.
Samples are solved one after another in a compiled loop (numba) and each starts from the previous
sample's multipliers: along a movement the postures change little, so most samples need one or two
steps. A demand the muscles cannot meet is solved as the *elastic* problem (``+ 1/(2 mu) |M x - b|^2``,
strictly concave dual) whose solution is the closest achievable activations; such samples are
flagged infeasible with their residual.

The single inequality row is exact by convexity: if the equality-only optimum satisfies it, it is the
optimum; otherwise the optimum has the row active and is the optimum with it as an equality.

:func:`reference_recruitment` solves the same problem with OSQP, one sample at a time, as the peer
the batched solver is checked and benchmarked against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from subjects.errors import IsotonicError

# Equality residual at which a sample counts as solved, relative to (1 + max |b|) (N m).
RESIDUAL_TOL = 1e-10
# A demand counts as met when the residual of the (elastic) solution stays below this (relative).
FEASIBLE_TOL = 1e-6
# Elastic weight, relative to the mean diagonal of M M^T: large enough for the elastic dual to be well
# conditioned (it then converges in tens of steps), small enough that a demand the muscles cannot
# meet leaves its shortfall where the muscles lack strength (the other rows met to ~0.1 N m).
_ELASTIC_MU = 1e-3
_MAX_NEWTON = 60
# The elastic (closest achievable) solution of an unmet demand is settled to this relative residual of
# its optimality condition: it is reported infeasible anyway, and its forces need not be exact.
_ELASTIC_TOL = 1e-7
_MAX_HALVINGS = 50


@dataclass(frozen=True)
class Recruitment:
    """Result of :func:`solve_recruitment` for N samples.

    Attributes
    ----------
    activation : ndarray, shape (N, n)
    multipliers : ndarray, shape (N, k)
        Lagrange multipliers of the rows (0 for an inactive inequality).
    feasible : ndarray of bool, shape (N,)
    residual : ndarray, shape (N, k)
        ``M x - b`` for the equality rows; for the inequality row ``max(0, m x - h)``.
    inequality_active : ndarray of bool, shape (N,)
    iterations : int
        Newton steps over all samples.
    """

    activation: np.ndarray
    multipliers: np.ndarray
    feasible: np.ndarray
    residual: np.ndarray
    inequality_active: np.ndarray
    iterations: int


# Inlined into the batch loop (a call per sample would build and count every array view it passes),
# with numpy's error model (no zero test per division: every divisor here is checked or positive).
@njit(cache=True, inline="always", error_model="numpy")
def _dual_value(M, b, lo, hi, lam, kk, mu, v):  # mu: (k,) per-row elastic weights
    n = M.shape[1]
    # v = M^T lam row by row: every v[i] gets the same sums in the same order (0 + M[0, i] lam[0] + ...)
    # as a loop over i outside, and the inner loop over muscles vectorises.
    l0 = lam[0]
    for i in range(n):
        v[i] = 0.0 + M[0, i] * l0
    for j in range(1, kk):
        lj = lam[j]
        for i in range(n):
            v[i] += M[j, i] * lj
    psi = 0.0
    for i in range(n):
        c = min(max(v[i], lo[i]), hi[i])
        psi += c * (v[i] - 0.5 * c)
    d = 0.0
    for j in range(kk):
        d += lam[j] * b[j] - 0.5 * mu[j] * lam[j] * lam[j]
    return d - psi


@njit(cache=True, inline="always", error_model="numpy")
def _gram5(M, v, lo, hi, H):
    """The lower triangle of the free muscles' Gram matrix for five rows, H[j, q] = sum over free i
    (``lo < v < hi``) with ``M[j, i] != 0`` of ``M[j, i] M[q, i]``, in muscle order: the general loop's
    sums, accumulated in registers (the 40-muscle body's case)."""
    h00 = h10 = h11 = h20 = h21 = h22 = h30 = h31 = h32 = h33 = h40 = h41 = h42 = h43 = h44 = 0.0
    for i in range(M.shape[1]):
        if lo[i] < v[i] < hi[i]:
            m0 = M[0, i]
            m1 = M[1, i]
            m2 = M[2, i]
            m3 = M[3, i]
            m4 = M[4, i]
            if m0 != 0.0:
                h00 += m0 * m0
            if m1 != 0.0:
                h10 += m1 * m0
                h11 += m1 * m1
            if m2 != 0.0:
                h20 += m2 * m0
                h21 += m2 * m1
                h22 += m2 * m2
            if m3 != 0.0:
                h30 += m3 * m0
                h31 += m3 * m1
                h32 += m3 * m2
                h33 += m3 * m3
            if m4 != 0.0:
                h40 += m4 * m0
                h41 += m4 * m1
                h42 += m4 * m2
                h43 += m4 * m3
                h44 += m4 * m4
    H[0, 0] = h00
    H[1, 0] = h10
    H[1, 1] = h11
    H[2, 0] = h20
    H[2, 1] = h21
    H[2, 2] = h22
    H[3, 0] = h30
    H[3, 1] = h31
    H[3, 2] = h32
    H[3, 3] = h33
    H[4, 0] = h40
    H[4, 1] = h41
    H[4, 2] = h42
    H[4, 3] = h43
    H[4, 4] = h44


@njit(cache=True, inline="always", error_model="numpy")
def _chol_solve(H, r, kk, d, L, y):
    """Solve H d = r for symmetric positive definite kk x kk H (Cholesky into the work array L, (k, k),
    forward result in y, (k,)). False if not PD."""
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


@njit(cache=True)
def _workspace(k, n):
    """Work arrays of :func:`_newton_one` for k rows and n muscles, allocated once per batch (a
    solve per sample would otherwise allocate nine small arrays per sample)."""
    return (np.empty(k), np.empty(n), np.empty(n), np.empty(k), np.empty(k), np.empty(k), np.empty((k, k)), np.empty((k, k)),
            np.empty(k))


@njit(cache=True, inline="always", error_model="numpy")
def _newton_one(M, b, lo, hi, lam, kk, elastic, x, max_iter, rel_tol, work, dropped):
    """Solve one sample with the first kk rows of M, starting from lam (updated in place).

    ``elastic`` (k,) are the rows' elastic weights relative to the Gram scale (0: an exact row);
    ``work`` the arrays of :func:`_workspace`; ``dropped`` the number of all-zero equality rows
    left out of M (they count in the Gram scale, the mean over rows). Returns (converged,
    iterations). x receives the activations.
    """
    mu, v, v_new, r, d, lam_new, H, L, y = work
    n = M.shape[1]
    scale = 0.0
    bmax = 0.0
    for j in range(kk):
        for i in range(n):
            scale += M[j, i] * M[j, i]
        bmax = max(bmax, abs(b[j]))
    scale = scale / (kk + dropped) + 1e-300
    for j in range(kk):
        mu[j] = elastic[j] * scale
    ridge = 1e-13 * scale
    tol = rel_tol * (1.0 + bmax)
    D = _dual_value(M, b, lo, hi, lam, kk, mu, v)
    for it in range(max_iter + 1):
        for i in range(n):
            x[i] = min(max(v[i], lo[i]), hi[i])
        rmax = 0.0
        if kk == 5:
            # The five rows' sums side by side (each in muscle order, as the loop below).
            s0 = b[0] - mu[0] * lam[0]
            s1 = b[1] - mu[1] * lam[1]
            s2 = b[2] - mu[2] * lam[2]
            s3 = b[3] - mu[3] * lam[3]
            s4 = b[4] - mu[4] * lam[4]
            for i in range(n):
                xi = x[i]
                s0 -= M[0, i] * xi
                s1 -= M[1, i] * xi
                s2 -= M[2, i] * xi
                s3 -= M[3, i] * xi
                s4 -= M[4, i] * xi
            r[0] = s0
            r[1] = s1
            r[2] = s2
            r[3] = s3
            r[4] = s4
            for j in range(5):
                rmax = max(rmax, abs(r[j]))
        else:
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
        if kk == 5:
            _gram5(M, v, lo, hi, H)
        else:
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
        if not _chol_solve(H, r, kk, d, L, y):
            return False, it
        slope = 0.0
        for j in range(kk):
            slope += r[j] * d[j]
        t = 1.0
        accepted = False
        D_new = D
        for _ in range(_MAX_HALVINGS):
            for j in range(kk):
                lam_new[j] = lam[j] + t * d[j]
            D_new = _dual_value(M, b, lo, hi, lam_new, kk, mu, v_new)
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


@njit(cache=True)
def _zero_rows(M, b, k_eq):
    """Which of the first k_eq rows are zero in M and b for every sample (early exit per row)."""
    N, k, n = M.shape
    zero = np.ones(k, np.bool_)
    for j in range(k):
        if j >= k_eq:
            zero[j] = False
            continue
        for t in range(N):
            if b[t, j] != 0.0:
                zero[j] = False
                break
            for i in range(n):
                if M[t, j, i] != 0.0:
                    zero[j] = False
                    break
            if not zero[j]:
                break
    return zero


@njit(cache=True, error_model="numpy")
def _solve_batch(M, b, lo, hi, k_eq, has_ineq, x_out, lam_out, ok_out, active_out, dropped=0):
    N, k, n = M.shape
    lam = np.zeros(k)
    lam_prev = np.zeros(k)
    x = np.empty(n)
    hard = np.zeros(k)
    loose = np.full(k, _ELASTIC_MU)
    work = _workspace(k, n)
    total = 0
    prev_infeasible = False
    for t in range(N):
        # Bounds given per sample (N, n), or one row (1, n) for every sample.
        lo_t = lo[t] if lo.shape[0] > 1 else lo[0]
        hi_t = hi[t] if hi.shape[0] > 1 else hi[0]
        conv = False
        active = False
        kk = k_eq
        # 1: every row exact (warm start, then cold); 2: every row elastic (closest achievable).
        # After an infeasible sample the next is most likely infeasible too: a quick exact attempt only.
        for stage in range(2):
            weights = hard if stage == 0 else loose
            for j in range(k):
                lam[j] = lam_prev[j]
            lam[k_eq:] = 0.0
            budget = (_MAX_NEWTON // 4 if prev_infeasible else _MAX_NEWTON) if stage == 0 else 4 * _MAX_NEWTON
            conv, it = _newton_one(M[t], b[t], lo_t, hi_t, lam, k_eq, weights, x, budget, RESIDUAL_TOL if stage == 0 else _ELASTIC_TOL,
                                   work, dropped)
            total += it
            if not conv and stage == 0 and not prev_infeasible:
                lam[:] = 0.0
                conv, it = _newton_one(M[t], b[t], lo_t, hi_t, lam, k_eq, weights, x, _MAX_NEWTON, RESIDUAL_TOL, work, dropped)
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
                if s > b[t, k_eq] + RESIDUAL_TOL * (1.0 + hmax):
                    # The optimum violates the inequality: by convexity it is active at the optimum.
                    active = True
                    kk = k
                    lam[k_eq] = lam_prev[k_eq]
                    conv, it = _newton_one(M[t], b[t], lo_t, hi_t, lam, k, weights, x, _MAX_NEWTON, RESIDUAL_TOL, work, dropped)
                    total += it
                    if not conv:
                        lam[:] = 0.0
                        conv, it = _newton_one(M[t], b[t], lo_t, hi_t, lam, k, weights, x, _MAX_NEWTON, RESIDUAL_TOL, work, dropped)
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


def _bounds(value, default: float, N: int, n: int) -> np.ndarray:
    """Activation bounds as the kernel takes them: (N, n) when given per sample, else one row (1, n)
    for every sample (no copy per sample)."""
    if value is None:
        return np.full((1, n), default)
    v = np.asarray(value, float)
    if v.ndim == 2 and v.shape[0] == N:
        return np.ascontiguousarray(np.broadcast_to(v, (N, n)))
    return np.ascontiguousarray(np.broadcast_to(v, (1, n)))


def _row_abs_max(a: np.ndarray) -> np.ndarray:
    """``np.abs(a).max(axis=1)`` for a few columns (N, k), column by column (the reduction over a
    short axis is numpy's slow case; the maximum is exact either way)."""
    out = np.abs(a[:, 0])
    for j in range(1, a.shape[1]):
        np.maximum(out, np.abs(a[:, j]), out=out)
    return out


@dataclass(frozen=True)
class PreparedMoments:
    """Moments per activation ``M`` (N, k, n) checked once (contiguous, finite, which rows are zero
    for every sample), for :func:`solve_recruitment` to solve many demands with (the robustness
    evaluation's repetitions): the results are those of passing ``M`` itself, bit for bit."""

    M: np.ndarray
    #: (k,) bool: rows of M that are zero for every sample.
    zero_rows: np.ndarray
    #: ``np.take(M, keep, axis=1)`` per kept-rows tuple (filled on use).
    kept: dict = field(default_factory=dict, compare=False, repr=False)


def prepare_moments(moment_per_activation) -> PreparedMoments:
    """``M`` (N, k, n) checked once for :func:`solve_recruitment` (see :class:`PreparedMoments`)."""
    M = np.ascontiguousarray(np.asarray(moment_per_activation, float))
    if M.ndim != 3:
        raise IsotonicError(f"moment_per_activation must have shape (N, k, n), got {M.shape}")
    if not math.isfinite(float(M.sum())) and not np.isfinite(M).all():
        raise IsotonicError("moments per activation and demands must be finite")
    N, k, n = M.shape
    zero = np.array([not M[:, j, :].any() for j in range(k)], bool) if N else np.zeros(k, bool)
    return PreparedMoments(M, zero)


def solve_recruitment(moment_per_activation, demand, lower=None, upper=None, *, inequality: bool = False) -> Recruitment:
    """Minimum-sum-of-squared-activation recruitment for N samples.

    Parameters
    ----------
    moment_per_activation : array_like, shape (N, k, n), or PreparedMoments
        ``M``: moment about each joint row per unit activation of each muscle (N m); prepared once
        (:func:`prepare_moments`) when many demands share it.
    demand : array_like, shape (N, k)
        ``b``: what the activations must produce (N m). With ``inequality`` the last row is
        ``m x <= h`` instead of an equality.
    lower, upper : array_like, shape (N, n) or (n,), optional
        Activation bounds (default 0 and 1); ``lower <= upper``.
    inequality : bool
        Treat the last row as an upper bound.
    Returns
    -------
    Recruitment
    """
    prepared = moment_per_activation if isinstance(moment_per_activation, PreparedMoments) else None
    if prepared is not None:
        M = prepared.M
    else:
        M = np.ascontiguousarray(np.asarray(moment_per_activation, float))
        if M.ndim != 3:
            raise IsotonicError(f"moment_per_activation must have shape (N, k, n), got {M.shape}")
    N, k, n = M.shape
    b = np.ascontiguousarray(np.broadcast_to(np.asarray(demand, float), (N, k)))
    lo = _bounds(lower, 0.0, N, n)
    hi = _bounds(upper, 1.0, N, n)
    # A finite sum means every term is finite (an inf or NaN cannot cancel); only an infinite or
    # NaN sum needs the element-wise look. (A prepared M was checked when it was prepared.)
    if prepared is None:
        finite = (math.isfinite(float(M.sum())) and math.isfinite(float(b.sum()))) or (np.isfinite(M).all() and np.isfinite(b).all())
    else:
        finite = math.isfinite(float(b.sum())) or bool(np.isfinite(b).all())
    if not finite:
        raise IsotonicError("moments per activation and demands must be finite")
    if (lower is not None or upper is not None) and np.any(lo > hi):
        raise IsotonicError("every activation lower bound must not exceed its upper bound")
    k_eq = k - 1 if inequality else k
    if k_eq < 1:
        raise IsotonicError("the recruitment needs at least one equality row besides the inequality (a joint whose moment must be met)")
    keep, M_kept = None, M
    if N:
        # Equality rows that are zero everywhere (a body without those degrees of freedom) are
        # left out: their multipliers stay exactly 0 and every other number comes out the same,
        # bit for bit, with fewer rows to carry.
        if prepared is None:
            zero = _zero_rows(M, b, k_eq)
        else:
            zero = prepared.zero_rows & (np.arange(k) < k_eq)
            for j in np.flatnonzero(zero):
                zero[j] = not b[:, j].any()
        if zero.any():
            keep = np.flatnonzero(~zero)
            if prepared is None:
                M_kept = np.take(M, keep, axis=1)
            else:
                M_kept = prepared.kept.get(tuple(keep))
                if M_kept is None:
                    M_kept = prepared.kept.setdefault(tuple(keep), np.take(M, keep, axis=1))
    return _solve_kept(M_kept, keep, b, lo, hi, k_eq, inequality)


def _solve_kept(M_kept: np.ndarray, keep: np.ndarray | None, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, k_eq: int,
                inequality: bool) -> Recruitment:
    """The solve of :func:`solve_recruitment` on the rows ``keep`` of its ``M`` (``M_kept``, (N, len(keep), n);
    ``keep`` None: every row), every other row zero in ``M`` and in ``b`` (N, k) at every sample."""
    N, _, n = M_kept.shape
    k = b.shape[1]
    x = np.empty((N, n))
    lam = np.zeros((N, k))
    ok = np.empty(N, np.bool_)
    active = np.zeros(N, np.bool_)
    iters = 0
    if keep is None:
        if N:
            iters = int(_solve_batch(M_kept, b, lo, hi, k_eq, bool(inequality), x, lam, ok, active))
        res = np.einsum("tji,ti->tj", M_kept, x) - b
    else:
        dropped = k - keep.size
        lam_kept = np.empty((N, keep.size))
        iters = int(_solve_batch(M_kept, np.take(b, keep, axis=1), lo, hi, k_eq - dropped, bool(inequality), x, lam_kept, ok, active,
                                 dropped))
        lam[:, keep] = lam_kept
        # M x - b from the kept rows only: einsum gives each row's sum the same way whatever the
        # other rows, and a left-out row's sum of (+-0.0) products of finite activations is +0.0,
        # so its residual is 0.0 - b (the rows einsum need not run over, ~2/5 of its work here).
        res = np.zeros((N, k))
        res[:, keep] = np.einsum("tji,ti->tj", M_kept, x)
        res -= b
    if inequality:
        res[:, -1] = np.where(active, res[:, -1], np.maximum(res[:, -1], 0.0))
    feasible = ok & (_row_abs_max(res) <= FEASIBLE_TOL * (1.0 + _row_abs_max(b))) if N else ok
    return Recruitment(activation=x, multipliers=lam, feasible=feasible, residual=res, inequality_active=active, iterations=iters)


def solve_recruitment_rows(moment_rows, rows, k: int, demand, *, inequality: bool = False) -> Recruitment:
    """:func:`solve_recruitment` (bounds 0 and 1) of a ``M`` (N, k, n) that is zero at every sample
    outside the rows ``rows``, given only those rows: the same result, bit for bit, without building
    ``M``, looking for its zero rows over every sample, or copying the kept ones out of it.

    Parameters
    ----------
    moment_rows : array_like, shape (N, len(rows), n)
        ``M[:, rows]``.
    rows : sequence of int, increasing
        The rows of ``M`` given (the others are zero: a body with no moment arms about some
        coordinates, :class:`subjects.body.NineMuscleBody`).
    k : int
        Rows of ``M``.
    demand : array_like, shape (N, k)
    inequality : bool
        The last row of ``M`` is an upper bound (:func:`solve_recruitment`).
    """
    Mr = np.ascontiguousarray(np.asarray(moment_rows, float))
    rows = np.asarray(rows, np.int64)
    if Mr.ndim != 3 or Mr.shape[1] != rows.size or not (np.all(np.diff(rows) > 0) and (rows.size == 0 or 0 <= rows[0] <= rows[-1] < k)):
        raise IsotonicError(f"moment_rows must have shape (N, {rows.size}, n) for increasing rows of {k}, got {Mr.shape}")
    N, _, n = Mr.shape
    b = np.ascontiguousarray(np.broadcast_to(np.asarray(demand, float), (N, k)))
    finite = (math.isfinite(float(Mr.sum())) and math.isfinite(float(b.sum()))) or (np.isfinite(Mr).all() and np.isfinite(b).all())
    if not finite:
        raise IsotonicError("moments per activation and demands must be finite")
    k_eq = k - 1 if inequality else k
    if k_eq < 1:
        raise IsotonicError("the recruitment needs at least one equality row besides the inequality (a joint whose moment must be met)")
    # The rows solve_recruitment would leave out (equality rows zero in M and b at every sample):
    # a row not given wherever its demand is zero; a given row only if it is zero too (early exit).
    given = np.zeros(k, bool)
    given[rows] = True
    zero = np.zeros(k, bool)
    if N:
        for j in np.flatnonzero(~given[:k_eq]):
            zero[j] = not b[:, j].any()
        zero[rows] = _zero_rows(Mr, np.take(b, rows, axis=1), int(np.sum(rows < k_eq)))
    if not np.array_equal(~zero, given):
        # A row without moment arms but with a demand (or a given row that is zero): the full problem.
        M = np.zeros((N, k, n))
        M[:, rows] = Mr
        return solve_recruitment(M, b, inequality=inequality)
    return _solve_kept(Mr, rows if zero.any() else None, b, _bounds(None, 0.0, N, n), _bounds(None, 1.0, N, n), k_eq, inequality)


def reference_recruitment(moment_per_activation, demand, lower=None, upper=None, *, inequality: bool = False) -> np.ndarray:
    """The same problem solved with OSQP, one sample at a time (the peer). Returns activations (N, n).

    OSQP is set up once with a dense constraint pattern and updated per sample; tolerances 1e-12 with
    solution polishing. Samples OSQP does not report solved are NaN.
    """
    import osqp
    import scipy.sparse as sp

    M = np.asarray(moment_per_activation, float)
    N, k, n = M.shape
    b = np.broadcast_to(np.asarray(demand, float), (N, k))
    lo = np.broadcast_to(np.zeros(n) if lower is None else np.asarray(lower, float), (N, n))
    hi = np.broadcast_to(np.ones(n) if upper is None else np.asarray(upper, float), (N, n))
    out = np.full((N, n), np.nan)
    rows = k + n

    def dense(t):
        return np.vstack([M[t], np.eye(n)]).ravel(order="F")

    # Every entry stored explicitly (zeros too), so the sparsity pattern is the same for every sample.
    C = sp.csc_matrix((dense(0) if N else np.zeros(rows * n), np.tile(np.arange(rows), n), np.arange(0, rows * n + 1, rows)), shape=(rows, n))
    solver = osqp.OSQP()
    big = 1e30
    solver.setup(
        sp.csc_matrix(sp.identity(n)), np.zeros(n), C, -big * np.ones(rows), big * np.ones(rows),
        verbose=False, polishing=True, eps_abs=1e-12, eps_rel=1e-12, max_iter=400_000, polish_refine_iter=20,
    )
    for t in range(N):
        low_rows = b[t].copy()
        if inequality:
            low_rows[-1] = -big
        solver.update(Ax=dense(t), l=np.concatenate([low_rows, lo[t]]), u=np.concatenate([b[t], hi[t]]))
        result = solver.solve(raise_error=False)
        status = str(result.info.status).lower()
        if "solved" in status and "inaccurate" not in status and result.x is not None:
            out[t] = np.clip(result.x, lo[t], hi[t])
    return out


def kkt_violation(moment_per_activation, demand, activation, multipliers, lower=None, upper=None, *, inequality: bool = False) -> np.ndarray:
    """Largest violation of the KKT conditions per sample, relative to the problem's scale, shape (N,).

    Stationarity with box bounds is ``x = clip(M^T lambda, lo, hi)``; primal feasibility ``M x = b``
    on the equality rows; for an inequality row ``m x <= h``, a multiplier of the sign that pushes
    ``m x`` down (``<= 0`` here) and complementary slackness ``lambda (h - m x) = 0``.
    """
    M = np.asarray(moment_per_activation, float)
    N, k, n = M.shape
    b = np.asarray(demand, float)
    lo = np.broadcast_to(np.zeros(n) if lower is None else np.asarray(lower, float), (N, n))
    hi = np.broadcast_to(np.ones(n) if upper is None else np.asarray(upper, float), (N, n))
    x = np.asarray(activation, float)
    lam = np.asarray(multipliers, float)
    scale = 1.0 + np.abs(b).max(axis=1)
    stat = np.abs(x - np.clip(np.einsum("tji,tj->ti", M, lam), lo, hi)).max(axis=1)
    r = np.einsum("tji,ti->tj", M, x) - b
    k_eq = k - 1 if inequality else k
    prim = np.abs(r[:, :k_eq]).max(axis=1) / scale if k_eq else np.zeros(N)
    if inequality:
        slack = -r[:, -1]
        prim = np.maximum(prim, np.maximum(-slack, 0.0) / scale)
        lam_scale = 1.0 + np.abs(lam).max(axis=1)
        prim = np.maximum(prim, np.maximum(lam[:, -1], 0.0) / lam_scale)
        prim = np.maximum(prim, np.abs(lam[:, -1] * slack) / (scale * lam_scale))
    return np.maximum(stat, prim)
