"""numpy's linear interpolation rule (``np.interp``) sample by sample, for compiled kernels that
interpolate on the way: the EMG synthesis (:mod:`subjects.emg`) and the fatigue capacity at the
samples (:mod:`subjects.fatigue`). Its own module so that neither of those imports the other."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def between(v0, v1, t0, t1, x):
    """np.interp inside the segment [t0, t1) (x not on the knot t0), NaN handling included."""
    slope = (v1 - v0) / (t1 - t0)
    u = slope * (x - t0) + v0
    if np.isnan(u):
        u = slope * (x - t1) + v1
        if np.isnan(u) and v0 == v1:
            u = v0
    return u


@njit(cache=True)
def interp_columns(t_out, t_in, values, out):
    """``out[:, c] = np.interp(t_out, t_in, values[:, c])`` for every column, one segment search for
    all of them, the same numbers: numpy's rule (the segment's slope, the knot's value where a time
    falls on a knot, the end values outside) for increasing ``t_out`` and ``t_in`` (at least one knot)."""
    last = t_in.shape[0] - 1
    m = values.shape[1]
    j = 0
    for k in range(t_out.shape[0]):
        x = t_out[k]
        if np.isnan(x):
            for c in range(m):
                out[k, c] = x
            continue
        if x < t_in[0]:
            for c in range(m):
                out[k, c] = values[0, c]
            continue
        if x > t_in[last]:
            for c in range(m):
                out[k, c] = values[last, c]
            continue
        while j < last and t_in[j + 1] <= x:
            j += 1
        if j == last or t_in[j] == x:
            for c in range(m):
                out[k, c] = values[j, c]
        else:
            for c in range(m):
                out[k, c] = between(values[j, c], values[j + 1, c], t_in[j], t_in[j + 1], x)
