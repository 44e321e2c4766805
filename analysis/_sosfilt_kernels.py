"""The compiled loops of :mod:`analysis.filtering` (their own module: ``analysis`` imports numba
only when a signal is filtered)."""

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
    """:func:`one` on ``a`` and ``b`` at once: in lockstep over the shorter one's length (two
    independent recurrences interleaved), then the rest of the longer one alone."""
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
    if a.shape[0] > m:
        one(sos, a[m:], za)
    elif b.shape[0] > m:
        one(sos, b[m:], zb)
