"""The compiled loops of :mod:`analysis.filtering` (their own module: ``analysis`` imports numba
only when a signal is filtered). Each is scipy's ``_sosfilt`` loop, in place on the signals and
their states; the several-signal ones interleave independent recurrences and stop at the
shortest signal, leaving the rest to the caller."""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def one(sos, x, z):
    """scipy's ``_sosfilt`` loop on one signal, in place: ``x`` (n,) and the state ``z`` (S, 2)."""
    for n in range(x.shape[0]):
        x_cur = x[n]
        for s in range(sos.shape[0]):
            x_new = sos[s, 0] * x_cur + z[s, 0]
            z[s, 0] = sos[s, 1] * x_cur - sos[s, 4] * x_new + z[s, 1]
            z[s, 1] = sos[s, 2] * x_cur - sos[s, 5] * x_new
            x_cur = x_new
        x[n] = x_cur


@njit(cache=True, nogil=True)
def pair(sos, a, za, b, zb):
    """:func:`one` on ``a`` and ``b`` at once, in lockstep (two independent recurrences
    interleaved) over the shorter one's length ``m``; returns ``m``."""
    m = min(a.shape[0], b.shape[0])
    for n in range(m):
        xa = a[n]
        xb = b[n]
        for s in range(sos.shape[0]):
            na = sos[s, 0] * xa + za[s, 0]
            nb = sos[s, 0] * xb + zb[s, 0]
            za[s, 0] = sos[s, 1] * xa - sos[s, 4] * na + za[s, 1]
            zb[s, 0] = sos[s, 1] * xb - sos[s, 4] * nb + zb[s, 1]
            za[s, 1] = sos[s, 2] * xa - sos[s, 5] * na
            zb[s, 1] = sos[s, 2] * xb - sos[s, 5] * nb
            xa = na
            xb = nb
        a[n] = xa
        b[n] = xb
    return m


@njit(cache=True, nogil=True)
def quad(sos, a, za, b, zb, c, zc, d, zd):
    """:func:`one` on four signals in lockstep over the shortest one's length ``m``; returns ``m``."""
    m = min(min(a.shape[0], b.shape[0]), min(c.shape[0], d.shape[0]))
    for n in range(m):
        xa = a[n]
        xb = b[n]
        xc = c[n]
        xd = d[n]
        for s in range(sos.shape[0]):
            b0 = sos[s, 0]
            b1 = sos[s, 1]
            b2 = sos[s, 2]
            a1 = sos[s, 4]
            a2 = sos[s, 5]
            na = b0 * xa + za[s, 0]
            nb = b0 * xb + zb[s, 0]
            nc = b0 * xc + zc[s, 0]
            nd = b0 * xd + zd[s, 0]
            za[s, 0] = b1 * xa - a1 * na + za[s, 1]
            zb[s, 0] = b1 * xb - a1 * nb + zb[s, 1]
            zc[s, 0] = b1 * xc - a1 * nc + zc[s, 1]
            zd[s, 0] = b1 * xd - a1 * nd + zd[s, 1]
            za[s, 1] = b2 * xa - a2 * na
            zb[s, 1] = b2 * xb - a2 * nb
            zc[s, 1] = b2 * xc - a2 * nc
            zd[s, 1] = b2 * xd - a2 * nd
            xa = na
            xb = nb
            xc = nc
            xd = nd
        a[n] = xa
        b[n] = xb
        c[n] = xc
        d[n] = xd
    return m
