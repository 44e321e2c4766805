"""Bin a signal by knee angle over the repetitions of a set (the paper's Fig. 11).

"At 60 degrees, this average data point is the culmination of the data points from all 10
repetitions between 60 and 60.5 degrees": every sample of every repetition whose knee angle falls
in a 0.5° bin is pooled, and the bin's mean and standard deviation are taken over that pool.

Bin edges
---------
Bin ``k`` covers ``[lo + k*w, lo + (k+1)*w)``: closed below, open above, and is labelled by its
lower edge (the paper's "60" bin is [60, 60.5)). The top bin is closed at both ends so that a sample
at exactly ``hi`` (90°) is counted. Samples outside ``[lo, hi]`` or with a NaN value are ignored.

Too few samples
---------------
A bin is *valid* only when it pools at least ``min_samples`` samples (two, so that a standard
deviation exists) from at least ``min_reps`` repetitions. Invalid bins keep whatever mean they have
(NaN when empty) but carry ``valid = False`` and their counts; everything downstream uses valid
bins only, and the tables show the flag and counts next to the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from subjects.errors import IsotonicError

__all__ = ["BinParams", "BinnedCurve", "bin_edges", "bin_by_angle"]


@dataclass(frozen=True)
class BinParams:
    """Angle bins and the minimum data a bin needs.

    Attributes
    ----------
    width_deg : float
        Bin width, degrees (the paper's 0.5°).
    lo_deg, hi_deg : float
        Range of knee flexion binned, degrees; ``(hi - lo) / width`` must be a whole number.
    min_samples : int
        Fewest pooled samples for a valid bin (at least 2, for a standard deviation).
    min_rep_fraction : float
        Fewest contributing repetitions for a valid bin, as a fraction of the repetitions binned
        (rounded up, and at least one). With 10 repetitions and 0.5, five must pass through the bin.
    """

    width_deg: float = 0.5
    lo_deg: float = 45.0
    hi_deg: float = 90.0
    min_samples: int = 2
    min_rep_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not self.width_deg > 0 or not self.hi_deg > self.lo_deg:
            raise IsotonicError("bins need a positive width and hi_deg > lo_deg")
        n = (self.hi_deg - self.lo_deg) / self.width_deg
        if abs(n - round(n)) > 1e-9:
            raise IsotonicError(
                f"the range {self.lo_deg:g}-{self.hi_deg:g}° is not a whole number of {self.width_deg:g}° bins"
            )
        if self.min_samples < 2:
            raise IsotonicError("min_samples must be at least 2 (a standard deviation needs two samples)")
        if not 0 <= self.min_rep_fraction <= 1:
            raise IsotonicError("min_rep_fraction must lie in [0, 1]")

    @property
    def n_bins(self) -> int:
        """Number of bins."""
        return int(round((self.hi_deg - self.lo_deg) / self.width_deg))

    def to_dict(self) -> dict:
        """Plain dictionary, with the edge convention spelled out (for the JSON output)."""
        return {
            "width_deg": self.width_deg,
            "lo_deg": self.lo_deg,
            "hi_deg": self.hi_deg,
            "n_bins": self.n_bins,
            "min_samples": self.min_samples,
            "min_rep_fraction": self.min_rep_fraction,
            "edges": "[lower, upper) labelled by the lower edge; top bin closed",
        }


def bin_edges(params: BinParams = BinParams()) -> np.ndarray:
    """Bin edges, degrees, shape (n_bins + 1,), increasing from ``lo_deg`` to ``hi_deg``."""
    return params.lo_deg + params.width_deg * np.arange(params.n_bins + 1)


@dataclass(frozen=True, eq=False)
class BinnedCurve:
    """Mean and standard deviation of a signal per knee-angle bin.

    Attributes
    ----------
    edges_deg : ndarray, shape (n_bins + 1,)
        Bin edges, degrees.
    mean : ndarray, shape (n_bins,)
        Mean of the pooled samples per bin (unit of the signal); NaN only where a bin is empty.
    sd : ndarray, shape (n_bins,)
        Sample standard deviation (ddof = 1) of the pooled samples; NaN where fewer than two.
    n_samples : ndarray of int, shape (n_bins,)
        Samples pooled per bin.
    n_reps : ndarray of int, shape (n_bins,)
        Repetitions with at least one sample in the bin.
    valid : ndarray of bool, shape (n_bins,)
        Whether the bin has enough data (see the module docstring).
    n_reps_total : int
        Repetitions that were binned.
    """

    edges_deg: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    n_samples: np.ndarray
    n_reps: np.ndarray
    valid: np.ndarray
    n_reps_total: int

    @property
    def lower_deg(self) -> np.ndarray:
        """Lower edge of each bin (its label), degrees, shape (n_bins,)."""
        return self.edges_deg[:-1]

    @property
    def centers_deg(self) -> np.ndarray:
        """Centre of each bin, degrees, shape (n_bins,)."""
        return 0.5 * (self.edges_deg[:-1] + self.edges_deg[1:])

    @property
    def n_valid(self) -> int:
        """Number of valid bins."""
        return int(np.count_nonzero(self.valid))

    @property
    def coverage(self) -> float:
        """Fraction of the bins that are valid."""
        return self.n_valid / self.valid.size

    def to_frame(self) -> pd.DataFrame:
        """One row per bin: ``knee_lo_deg``, ``knee_hi_deg``, ``mean``, ``sd``, ``n_samples``,
        ``n_reps``, ``valid``. Statistics of invalid bins are blanked (None), never left as a
        stray NaN beside a number that looks usable."""
        mean = [float(m) if v else None for m, v in zip(self.mean, self.valid)]
        sd = [float(s) if v else None for s, v in zip(self.sd, self.valid)]
        return pd.DataFrame(
            {
                "knee_lo_deg": self.edges_deg[:-1],
                "knee_hi_deg": self.edges_deg[1:],
                "mean": pd.array(mean, dtype="Float64"),
                "sd": pd.array(sd, dtype="Float64"),
                "n_samples": self.n_samples,
                "n_reps": self.n_reps,
                "valid": self.valid,
            }
        )


def _bin_index(angle_deg: np.ndarray, params: BinParams) -> np.ndarray:
    """Bin of each angle, -1 outside the range. Floor with a small tolerance so that an angle
    that is an edge in decimal (60.5) but a hair below it in binary floating point (60.49999...)
    still falls in the bin it names."""
    x = (angle_deg - params.lo_deg) / params.width_deg
    k = np.floor(x + 1e-9).astype(np.int64)
    k[k == params.n_bins] = params.n_bins - 1  # top edge: closed
    k[(x < -1e-9) | (x > params.n_bins + 1e-9) | ~np.isfinite(x)] = -1
    return k


def bin_by_angle(
    angles_deg: Sequence[np.ndarray], values: Sequence[np.ndarray], params: BinParams = BinParams()
) -> BinnedCurve:
    """Pool the samples of all repetitions by knee-angle bin.

    Parameters
    ----------
    angles_deg : sequence of ndarray, each shape (n_r,)
        Knee flexion of each repetition's samples, degrees.
    values : sequence of ndarray, each shape (n_r,)
        The signal at those samples (e.g. normalised EMG, or true muscle force in N). NaN samples
        are left out.
    params : BinParams

    Returns
    -------
    BinnedCurve
    """
    if len(angles_deg) != len(values):
        raise IsotonicError(f"{len(angles_deg)} angle arrays but {len(values)} value arrays")
    nb = params.n_bins
    angles = [np.asarray(a, dtype=float) for a in angles_deg]
    vals = [np.asarray(v, dtype=float) for v in values]
    for a, v in zip(angles, vals):
        if a.shape != v.shape:
            raise IsotonicError(f"a repetition has {a.size} angles but {v.size} values")
    # All repetitions in one pass (the samples in repetition order, as one loop per repetition
    # would gather them: the sums below are the same, term for term).
    a = np.concatenate([x.ravel() for x in angles]) if angles else np.zeros(0)
    v = np.concatenate([x.ravel() for x in vals]) if vals else np.zeros(0)
    rep = np.repeat(np.arange(len(angles)), [x.size for x in angles])
    k = _bin_index(a, params)
    keep = (k >= 0) & np.isfinite(v)
    idx, val = k[keep], v[keep]
    # Repetitions with a sample in each bin.
    n_reps = (np.bincount(rep[keep] * nb + idx, minlength=len(angles) * nb).reshape(len(angles), nb) > 0).sum(axis=0)

    n = np.bincount(idx, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(idx, weights=val, minlength=nb) / n
        # Two-pass variance: deviations from the bin mean, not sum of squares minus square of sum,
        # which cancels badly when the spread is small against the level.
        ss = np.bincount(idx, weights=(val - mean[idx]) ** 2, minlength=nb)
        sd = np.sqrt(ss / (n - 1))
    mean[n == 0] = np.nan
    sd[n < 2] = np.nan
    need_reps = max(1, int(np.ceil(params.min_rep_fraction * len(values) - 1e-9)))
    valid = (n >= params.min_samples) & (n_reps >= need_reps)
    return BinnedCurve(
        edges_deg=bin_edges(params),
        mean=mean,
        sd=sd,
        n_samples=n,
        n_reps=n_reps,
        valid=valid,
        n_reps_total=len(values),
    )
