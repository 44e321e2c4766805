"""Zero-phase second-order-section filtering of several signals at once, bit for bit
:func:`scipy.signal.sosfiltfilt`.

Why not scipy's function itself: a recursive filter is bound by the latency of its recurrence
(each output sample waits for the previous one through every section), so one signal keeps a
core's arithmetic units mostly idle. A session's EMG is a handful of independent runs (one per
recorded block); filtering four (or two) of them in lockstep fills the pipeline with the others'
work. Measured on 2 kHz session EMG (the 4-section band-pass and 2-section low-pass of
``analysis.emg``): the envelope of a session in 22 ms against scipy's 37-43 ms (best of 15).

The arithmetic is scipy's own, operation for operation (``scipy/signal/_sosfilt.pyx``: direct
form II transposed, ``x_new = b0 x + z0; z0 = b1 x - a1 x_new + z1; z1 = b2 x - a2 x_new``), with
scipy's padding (:func:`scipy.signal.sosfiltfilt`'s ``odd`` and ``even`` extensions), its initial
conditions (:func:`scipy.signal.sosfilt_zi` times the first sample of each pass) and its
trimming; numba compiles it without fast-math, so no operation is reordered or fused. On x86-64,
where scipy's wheels are built for the baseline instruction set (no fused multiply-add), every
output equals scipy's exactly (tests/analysis/test_filtering.py compares them); where scipy's
compiler fuses multiply-adds (aarch64), the two agree to rounding.
"""

from __future__ import annotations

from typing import Sequence, Union

import numpy as np
from scipy import signal

__all__ = ["pad_length", "sosfiltfilt_many"]

PADTYPES = ("odd", "even")


def pad_length(sos: np.ndarray) -> int:
    """scipy's default pad length of :func:`scipy.signal.sosfiltfilt` for ``sos``: 3 x the taps."""
    sos = np.asarray(sos, float)
    ntaps = 2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * ntaps


def _extend(x: np.ndarray, edge: int, padtype: str) -> np.ndarray:
    """scipy's ``odd_ext`` / ``even_ext`` of ``x`` by ``edge`` samples at each end (a new array)."""
    if edge == 0:
        return np.array(x, dtype=float)
    n = x.shape[0]
    out = np.empty(n + 2 * edge)
    out[edge:edge + n] = x
    if padtype == "odd":
        np.subtract(2.0 * x[0], x[edge:0:-1], out=out[:edge])
        np.subtract(2.0 * x[-1], x[-2:-(edge + 2):-1], out=out[edge + n:])
    else:
        out[:edge] = x[edge:0:-1]
        out[edge + n:] = x[-2:-(edge + 2):-1]
    return out


def _filter_all(sos: np.ndarray, items: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Filter every ``(signal, state)`` in place, four (or two) signals in lockstep at a time.

    The longest signals go together; a group runs to its shortest member's end and the others'
    remaining samples (with their states) go back to the pool. Which signals share a kernel call
    does not change any number: each keeps its own state and its own order of operations."""
    from analysis._sosfilt_kernels import one, pair, quad  # numba: loaded when a signal is first filtered

    pool = [(x, z) for x, z in items if x.shape[0]]
    while pool:
        pool.sort(key=lambda item: item[0].shape[0], reverse=True)
        if len(pool) >= 4:
            group, pool = pool[:4], pool[4:]
            m = quad(sos, *[v for item in group for v in item])
        elif len(pool) >= 2:
            group, pool = pool[:2], pool[2:]
            m = pair(sos, *[v for item in group for v in item])
        else:
            one(sos, *pool[0])
            return
        pool += [(x[m:], z) for x, z in group if x.shape[0] > m]


def _passes(sos: np.ndarray, bufs: list[np.ndarray], zi: np.ndarray) -> None:
    """Forward then backward pass over every buffer, in place; each pass starts from scipy's
    initial state, ``sosfilt_zi`` times the pass's first sample."""
    for backward in (False, True):
        views = [b[::-1] if backward else b for b in bufs]
        _filter_all(sos, [(v, zi * v[0]) for v in views])


def sosfiltfilt_many(sos: np.ndarray, signals: Sequence[np.ndarray], padtype: str = "odd",
                     padlen: Union[None, int, Sequence[int]] = None) -> list[np.ndarray]:
    """``[scipy.signal.sosfiltfilt(sos, x, padtype=padtype, padlen=padlen) for x in signals]``,
    the same numbers, faster.

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
        Second-order sections (float64).
    signals : sequence of ndarray, each shape (n_i,)
        1-D signals of any lengths (each longer than the pad).
    padtype : {"odd", "even"}
        scipy's extension at both ends (``None`` padding is not offered).
    padlen : int or sequence of int, optional
        Samples of padding at each end (one for all signals, or one per signal); default scipy's
        (:func:`pad_length`).

    Returns
    -------
    list of ndarray, each shape (n_i,)
        The filtered signals (float64).

    Raises
    ------
    ValueError
        As scipy: a signal not longer than the pad, a 2-D signal, an unknown ``padtype``.
    """
    sos = np.ascontiguousarray(sos, dtype=float)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError("sos array must be shape (n_sections, 6)")
    if padtype not in PADTYPES:
        raise ValueError(f"padtype must be one of {PADTYPES}, got {padtype!r}")
    xs = [np.asarray(x, dtype=float) for x in signals]
    if padlen is None or np.ndim(padlen) == 0:
        edges = [pad_length(sos) if padlen is None else int(padlen)] * len(xs)
    else:
        edges = [int(e) for e in padlen]
        if len(edges) != len(xs):
            raise ValueError(f"padlen gives {len(edges)} pad lengths for {len(xs)} signals")
    for x, edge in zip(xs, edges):
        if x.ndim != 1:
            raise ValueError(f"signals must be 1-D, got shape {x.shape}")
        if edge < 0 or (edge > 0 and x.shape[0] <= edge):
            raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    zi = signal.sosfilt_zi(sos)
    bufs = [_extend(x, edge, padtype) for x, edge in zip(xs, edges)]
    _passes(sos, bufs, zi)
    return [b[edge:b.shape[0] - edge] if edge > 0 else b for b, edge in zip(bufs, edges)]
