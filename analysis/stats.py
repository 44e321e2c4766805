"""Cohort statistics: per-set mean and SD (Fig. 13), linear fit against f5d, paired one-tailed tests.

Why paired: every subject performs every set, and the level of normalised EMG differs a lot
between subjects (electrode placement, skin, how maximal the MVC was). Testing the within-subject
differences removes that between-subject variance, which an unpaired test would count as noise.

Why one-tailed: the hypotheses are directional and fixed before the data by the design of the
experiment. Adjacent sets: the set with the higher desired force f5d produces higher EMG (H1:
mean(b - a) > 0). Benchmark: the proposed method deviates less than constant torque (H1:
mean(constant - proposed) > 0). A difference in the other direction is a failure of the method,
not a finding the test needs to detect.

Effect size: Cohen's d_z = mean(d) / sd(d) of the paired differences (ddof = 1), so that
``t = d_z * sqrt(n)``.

Missing data are handled pairwise: each test uses the subjects that have both values and reports
its ``n``. Degenerate cases (fewer than two pairs, zero spread) give ``None`` with a ``note``, never
NaN or infinity.

What a reviewer expects beyond the paper (issue 16), each from a well-kept library:

- `rm_anova`: one-way repeated-measures ANOVA over the sets, Greenhouse–Geisser corrected
  (``pingouin.rm_anova``; Mauchly's test of sphericity and the Huynh–Feldt epsilon alongside).
  Complete cases only: a subject missing any set is dropped, and counted.
- `holm`: Holm's step-down correction over the family of adjacent-set tests
  (``pingouin.multicomp``), which controls the family-wise error rate
  without assuming the tests independent (Holm 1979).
- `mixed_slope`: linear mixed model ``EMG ~ f5d + (1 + f5d | subject)`` by REML
  (``statsmodels.regression.mixed_linear_model.MixedLM``): the cohort's slope of normalised EMG on
  f5d with every subject's own level and own slope, tested with t on subjects - 1 df (statsmodels'
  normal z is far too liberal in small cohorts). Non-convergence is reported, never raised.
- `subject_slope_test`: the same slope by the summary-statistics route (one least-squares slope per
  subject, then a one-sample t-test; Holmes & Friston 1998). For complete, balanced data — every
  subject at the same f5d levels — its estimate and standard error equal the REML mixed model's
  whenever that model's random-effects covariance is not on the boundary, and it cannot fail to
  converge: the fast path for power sweeps (``scipy.stats.ttest_1samp``, ``t`` with ``n - 1`` df
  instead of the mixed model's normal ``z``, so slightly more conservative in small cohorts).
- `mean_ci`: 95 % t-interval of a mean over subjects (``scipy.stats.ttest_1samp``), for the set
  means and the benchmark reduction; every `PairedTest` carries the interval of its mean difference.
- `welch_ttest`: the paper-literal reading of "compared ... with t-tests": unpaired Welch tests,
  one-tailed. They ignore the pairing, so the between-subject spread of EMG level counts as noise:
  an alternative for comparison with the paper, not the primary analysis.
- `set_statistics`: all of the above on one per-subject-per-set table, no files: what ``isotonic
  analyze`` reports and what a power sweep runs on each virtual cohort; `benchmark_statistics`
  the same for the constant-torque benchmark at one f5d.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from scipy import stats as sps

from subjects.errors import IsotonicError

__all__ = [
    "Summary",
    "summarize",
    "LinearFit",
    "linear_fit",
    "PairedTest",
    "paired_ttest",
    "adjacent_set_tests",
    "mean_ci",
    "holm",
    "RMAnova",
    "rm_anova",
    "MixedSlope",
    "mixed_slope",
    "SlopeTest",
    "subject_slope_test",
    "WelchTest",
    "welch_ttest",
    "adjacent_welch_tests",
    "SetStatistics",
    "set_statistics",
    "BenchmarkStatistics",
    "benchmark_statistics",
    "CI_LEVEL",
]

CI_LEVEL = 0.95  # every confidence interval in the analysis


def import_libraries() -> None:
    """Import the statistics libraries this module uses (pingouin, statsmodels; 0.6 s cold) ahead
    of the first test. The folder analysis calls it in its own process while its workers read
    sessions, so that a cold ``isotonic analyze`` does not import them on one core after the
    sessions. A library that fails to import is reported where it is used, not here."""
    try:
        import pingouin  # noqa: F401
        import statsmodels.regression.mixed_linear_model  # noqa: F401
        import statsmodels.stats.anova  # noqa: F401
    except ImportError:
        pass


def _finite(x: Sequence[float | None]) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in x], dtype=float)
    return a[np.isfinite(a)]


@dataclass(frozen=True)
class Summary:
    """Mean and sample SD (ddof = 1) of the finite values; ``sd`` is None when n < 2."""

    n: int
    mean: float | None
    sd: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(values: Sequence[float | None]) -> Summary:
    """Mean and standard deviation over subjects, ignoring missing (None/NaN) values.

    Parameters
    ----------
    values : sequence of float or None, shape (n_subjects,)
    """
    a = _finite(values)
    if a.size == 0:
        return Summary(0, None, None)
    return Summary(int(a.size), float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else None)


@dataclass(frozen=True)
class LinearFit:
    """Least-squares line ``y = slope * x + intercept`` and its coefficient of determination.

    ``r2 = 1 - SS_res / SS_tot`` (equal to the squared Pearson correlation for a line with
    intercept). None when fewer than three points or no spread in x or y.
    """

    n: int
    slope: float | None
    intercept: float | None
    r2: float | None
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def linear_fit(x: Sequence[float], y: Sequence[float | None]) -> LinearFit:
    """Fit a straight line to (x, y) pairs with finite y.

    Parameters
    ----------
    x : sequence of float, shape (n,)
        E.g. f5d, N.
    y : sequence of float or None, shape (n,)
        E.g. mean normalised EMG, fraction of MVC.
    """
    xa = np.asarray(x, dtype=float)
    ya = np.array([np.nan if v is None else v for v in y], dtype=float)
    if xa.shape != ya.shape:
        raise IsotonicError(f"linear fit needs x and y of equal length, got {xa.size} and {ya.size}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    # Two points always lie on a line: R^2 = 1 says nothing, so three are required.
    if n < 3:
        return LinearFit(n, None, None, None, f"{n} points; a fit needs at least 3")
    if np.ptp(xa) == 0 or np.ptp(ya) == 0:
        return LinearFit(n, None, None, None, "no spread in x or y")
    slope, intercept = np.polyfit(xa, ya, 1)
    resid = ya - (slope * xa + intercept)
    r2 = 1.0 - float(np.sum(resid**2)) / float(np.sum((ya - ya.mean()) ** 2))
    return LinearFit(n, float(slope), float(intercept), r2)


@dataclass(frozen=True)
class PairedTest:
    """One-tailed paired t-test of H1: mean(b - a) > 0.

    Attributes
    ----------
    n : int
        Pairs used.
    mean_diff : float or None
        Mean of ``b - a``.
    t : float or None
        ``mean(d) / (sd(d) / sqrt(n))``, ``n - 1`` degrees of freedom.
    p_one_tailed : float or None
        ``P(T >= t)`` under H0.
    cohens_dz : float or None
        ``mean(d) / sd(d)``.
    note : str
        Why a value is None.
    ci95 : (float, float) or None
        Two-sided 95 % t-interval of ``mean(b - a)`` (``n - 1`` df); None with fewer than 2 pairs.
    """

    n: int
    mean_diff: float | None
    t: float | None
    p_one_tailed: float | None
    cohens_dz: float | None
    note: str = ""
    ci95: tuple[float, float] | None = None

    @property
    def df(self) -> int:
        """Degrees of freedom, ``n - 1``."""
        return self.n - 1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["df"] = self.df
        d["ci95"] = None if self.ci95 is None else [float(v) for v in self.ci95]
        return d


def paired_ttest(a: Sequence[float | None], b: Sequence[float | None]) -> PairedTest:
    """One-tailed paired t-test that ``b`` exceeds ``a`` (see the module docstring for why).

    Parameters
    ----------
    a, b : sequence of float or None, shape (n_subjects,)
        Paired values per subject; a pair with a missing member is left out.

    Returns
    -------
    PairedTest
    """
    aa = np.array([np.nan if v is None else v for v in a], dtype=float)
    bb = np.array([np.nan if v is None else v for v in b], dtype=float)
    if aa.shape != bb.shape:
        raise IsotonicError(f"paired test needs equal-length samples, got {aa.size} and {bb.size}")
    d = (bb - aa)[np.isfinite(aa) & np.isfinite(bb)]
    n = int(d.size)
    if n < 2:
        return PairedTest(n, float(d.mean()) if n else None, None, None, None, f"{n} complete pair(s); a test needs 2")
    mean = float(d.mean())
    sd = float(d.std(ddof=1))
    if sd == 0:
        return PairedTest(n, mean, None, None, None, "all paired differences are equal; t is undefined", (mean, mean))
    t = mean / (sd / math.sqrt(n))
    p = float(sps.t.sf(t, n - 1))
    return PairedTest(n, mean, float(t), p, mean / sd, "", mean_ci(d))


def adjacent_set_tests(labels: Sequence[str], values: np.ndarray) -> list[tuple[str, str, PairedTest]]:
    """Paired one-tailed tests between adjacent sets, H1: the later set has the higher value.

    Parameters
    ----------
    labels : sequence of str, shape (n_sets,)
        Set labels in increasing order of f5d.
    values : ndarray, shape (n_subjects, n_sets)
        Per-subject values (NaN where missing), e.g. mean normalised EMG.

    Returns
    -------
    list of (a, b, PairedTest)
        One per adjacent pair, ``b`` the set with the higher f5d.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2 or v.shape[1] != len(labels):
        raise IsotonicError(f"values must be (n_subjects, {len(labels)}), got {v.shape}")
    return [(labels[i], labels[i + 1], paired_ttest(v[:, i], v[:, i + 1])) for i in range(len(labels) - 1)]


# --------------------------------------------------------------------------------------------
# Intervals and multiplicity


def mean_ci(values: Sequence[float | None], level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Two-sided t confidence interval of a mean over subjects (``scipy.stats.ttest_1samp``).

    Parameters
    ----------
    values : sequence of float or None, shape (n_subjects,)
        Missing (None/NaN) values are left out.
    level : float
        Confidence level, default 0.95.

    Returns
    -------
    (low, high) or None
        None with fewer than 2 values; ``(m, m)`` when every value equals ``m``.
    """
    a = _finite(values)
    if a.size < 2:
        return None
    if np.ptp(a) == 0:
        return (float(a[0]), float(a[0]))
    ci = sps.ttest_1samp(a, 0.0).confidence_interval(level)
    return (float(ci.low), float(ci.high))


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm-adjusted p-values (``pingouin.multicomp(method="holm")``).

    ``p_(i) -> max_{j <= i} min(1, (m - j + 1) p_(j))`` over the sorted p-values (Holm 1979); the
    same numbers as ``statsmodels.stats.multitest.multipletests(method="holm")`` (tested), whose
    Holm branch runs a full garbage collection on every call (about 60 ms in a large process):
    too slow for thousands of virtual cohorts. The family is the p-values that exist: a test that
    could not be computed (None/NaN) is left out of the family and stays None.

    Parameters
    ----------
    p_values : sequence of float or None, shape (m,)

    Returns
    -------
    list of float or None, shape (m,)
    """
    import pingouin as pg

    out: list[float | None] = [None] * len(p_values)
    idx = [i for i, p in enumerate(p_values) if p is not None and math.isfinite(p)]
    if idx:
        adjusted = pg.multicomp(np.array([float(p_values[i]) for i in idx]), alpha=0.05, method="holm")[1]
        for i, q in zip(idx, adjusted):
            out[i] = float(q)
    return out


def _none_if_nan(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------------------------
# Repeated-measures ANOVA


@dataclass(frozen=True)
class RMAnova:
    """One-way repeated-measures ANOVA of a per-subject-per-set table.

    Attributes
    ----------
    n_subjects : int
        Subjects used: those with a value in every set (complete cases).
    n_levels : int
        Sets (levels of the within-subject factor).
    n_dropped : int
        Subjects left out for a missing set.
    dropped : tuple of int
        Their row indices in the table.
    F, df1, df2, p :
        The uncorrected test: ``F(k - 1, (k - 1)(n - 1))``.
    p_corrected : float or None
        Greenhouse–Geisser corrected p: both df multiplied by `epsilon`.
    epsilon : float or None
        Greenhouse–Geisser epsilon, between ``1 / (k - 1)`` and 1 (1: sphericity holds).
    epsilon_hf : float or None
        Huynh–Feldt epsilon (capped at 1), less conservative; for reference.
    eta2_generalized : float or None
        Generalised eta squared (Bakeman 2005), the effect size pingouin reports.
    sphericity_W, sphericity_p : float or None
        Mauchly's test; None with fewer subjects than sets, where it is undefined.
    note : str
        Why a value is None, or what to know about the values.
    """

    n_subjects: int
    n_levels: int
    n_dropped: int
    dropped: tuple[int, ...]
    F: float | None = None
    df1: int | None = None
    df2: int | None = None
    p: float | None = None
    p_corrected: float | None = None
    epsilon: float | None = None
    epsilon_hf: float | None = None
    eta2_generalized: float | None = None
    sphericity_W: float | None = None
    sphericity_p: float | None = None
    note: str = ""
    correction: str = "Greenhouse-Geisser"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["dropped"] = list(self.dropped)
        return d


def rm_anova(values: np.ndarray) -> RMAnova:
    """Repeated-measures ANOVA over the sets, Greenhouse–Geisser corrected (``pingouin.rm_anova``).

    H0: the set means are equal. The test assumes normally distributed residuals and sphericity
    (equal variances of all pairwise differences between sets); the Greenhouse–Geisser correction
    (Greenhouse & Geisser 1959) scales both degrees of freedom by epsilon so that the test keeps its
    level when sphericity fails, which is likely here: the spread of normalised EMG grows with
    the force level (the paper's Fig. 12).

    Parameters
    ----------
    values : ndarray, shape (n_subjects, n_sets)
        Per-subject values (NaN where missing), e.g. mean normalised EMG per set.

    Returns
    -------
    RMAnova
        Complete cases only; fewer than 2 of them, fewer than 2 sets or no within-subject
        error variance give None statistics with a `note`.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2:
        raise IsotonicError(f"the ANOVA needs a (n_subjects, n_sets) table, got shape {v.shape}")
    n_all, k = v.shape
    keep = np.all(np.isfinite(v), axis=1)
    dropped = tuple(int(i) for i in np.flatnonzero(~keep))
    c = v[keep]
    n = int(c.shape[0])
    base = dict(n_subjects=n, n_levels=k, n_dropped=len(dropped), dropped=dropped)
    dropped_note = f"{len(dropped)} of {n_all} subject(s) left out for a missing set (complete cases)" if dropped else ""
    if k < 2:
        return RMAnova(**base, note=f"{k} set(s); the ANOVA needs at least 2")
    if n < 2:
        return RMAnova(**base, note="; ".join(x for x in (f"{n} subject(s) with every set; the ANOVA needs 2", dropped_note) if x))
    resid = c - c.mean(axis=1, keepdims=True) - c.mean(axis=0) + c.mean()
    if not np.any(np.abs(resid) > 1e-12 * max(1.0, float(np.abs(c).max()))):
        return RMAnova(**base, df1=k - 1, df2=(k - 1) * (n - 1), note="no within-subject error variance (every subject differs from the others by a constant); F is undefined")
    import pandas as pd
    import pingouin as pg

    wide = pd.DataFrame(c)
    # Long format: pingouin's wide-format path refuses fewer than 3 subjects; the long one does not.
    long = pd.DataFrame({"subject": np.repeat(np.arange(n), k), "set": np.tile(np.arange(k), n), "y": c.ravel()})
    notes = [dropped_note] if dropped_note else []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pingouin's and pandas' deprecation chatter
        try:
            row = pg.rm_anova(data=long, dv="y", within="set", subject="subject", correction=True).iloc[0]
        except ZeroDivisionError:
            # pingouin 0.7 always runs Mauchly's test inside rm_anova, and its formula divides by
            # zero for 2 subjects x 3 sets. The same ANOVA from statsmodels, epsilon from pingouin.
            row = _rm_anova_statsmodels(long, wide)
            notes.append("F from statsmodels AnovaRM (pingouin's rm_anova fails for this shape)")
        eps_hf = float(pg.epsilon(wide, correction="hf")) if k > 2 else 1.0
        spher = pg.sphericity(wide) if k > 2 and n >= k else None
    p = float(row["p_unc"])
    # pingouin corrects only with 3 or more sets; with 2, sphericity holds trivially (epsilon 1).
    p_corr = float(row["p_GG_corr"]) if "p_GG_corr" in row.index else p
    if k > 2 and n < k:
        notes.append(f"Mauchly's test needs at least {k} subjects; the Greenhouse-Geisser correction is applied regardless")
    return RMAnova(
        **base,
        F=_none_if_nan(row["F"]),
        df1=int(row["ddof1"]),
        df2=int(row["ddof2"]),
        p=_none_if_nan(p),
        p_corrected=_none_if_nan(p_corr),
        epsilon=_none_if_nan(row["eps"]),
        # Huynh-Feldt's formula has a non-positive denominator with very few subjects
        # (n - 1 <= (k - 1) * epsilon_GG): undefined there, not a negative epsilon.
        epsilon_hf=_none_if_nan(min(eps_hf, 1.0)) if eps_hf > 0 else None,
        eta2_generalized=_none_if_nan(row["ng2"]),
        sphericity_W=None if spher is None else _none_if_nan(spher.W),
        sphericity_p=None if spher is None else _none_if_nan(spher.pval),
        note="; ".join(notes),
    )


def _rm_anova_statsmodels(long, wide):
    """pingouin's rm_anova row from statsmodels' ``AnovaRM`` and ``pingouin.epsilon``.

    The Greenhouse-Geisser p is the F distribution's tail with both df multiplied by epsilon
    (Greenhouse & Geisser 1959), as pingouin computes it.
    """
    import pandas as pd
    import pingouin as pg
    from statsmodels.stats.anova import AnovaRM

    t = AnovaRM(long, "y", "subject", within=["set"]).fit().anova_table.iloc[0]
    F, df1, df2 = float(t["F Value"]), int(t["Num DF"]), int(t["Den DF"])
    eps = float(pg.epsilon(wide))
    return pd.Series(
        {"F": F, "ddof1": df1, "ddof2": df2, "p_unc": float(t["Pr > F"]), "p_GG_corr": float(sps.f.sf(F, eps * df1, eps * df2)), "eps": eps, "ng2": np.nan}
    )


# --------------------------------------------------------------------------------------------
# Slope of EMG on f5d: linear mixed model, and the summary-statistics fast path


MIXED_MODEL_FORMULA = "norm_emg ~ f5d + (1 + f5d | subject), REML (statsmodels MixedLM)"


@dataclass(frozen=True)
class MixedSlope:
    """The fixed slope of a linear mixed model with a random intercept and slope per subject.

    Attributes
    ----------
    n_subjects, n_obs : int
        Subjects and subject-set values used (every finite value; unbalanced data are fine).
    converged : bool
        Whether the REML optimiser converged; when not, every estimate is None and `note` says why.
    slope_per_N : float or None
        Cohort slope of normalised EMG on f5d, fraction of MVC per N.
    slope_ci : (float, float) or None
        Its 95 % interval, ``slope ± t_{df} * se``.
    se_per_N : float or None
    df : int or None
        Degrees of freedom of the slope's test: subjects - 1 (see `mixed_slope`).
    p : float or None
        Two-sided t test of slope = 0 with `df` degrees of freedom.
    p_one_tailed : float or None
        H1: slope > 0 (the design's direction).
    p_wald_z : float or None
        statsmodels' own two-sided Wald z p-value (``pvalues``), for reference: it treats the
        slope's variance as known and is too small with few subjects.
    intercept : float or None
        Fixed intercept at f5d = 0 N, fraction of MVC.
    sd_intercept : float or None
        SD of the subjects' levels at the mean f5d of the data (fraction of MVC).
    sd_slope_per_N : float or None
        SD of the subjects' slopes, per N.
    corr_intercept_slope : float or None
    residual_sd : float or None
    boundary : bool
        A random-effects variance estimated at (or near) zero: a singular fit; the fixed slope
        and its test stand, the random-effects SDs say the data do not support that variance.
    note : str
    """

    n_subjects: int
    n_obs: int
    converged: bool
    slope_per_N: float | None = None
    slope_ci: tuple[float, float] | None = None
    se_per_N: float | None = None
    df: int | None = None
    p: float | None = None
    p_one_tailed: float | None = None
    p_wald_z: float | None = None
    intercept: float | None = None
    sd_intercept: float | None = None
    sd_slope_per_N: float | None = None
    corr_intercept_slope: float | None = None
    residual_sd: float | None = None
    boundary: bool = False
    note: str = ""
    model: str = MIXED_MODEL_FORMULA

    def to_dict(self) -> dict:
        d = asdict(self)
        d["slope_ci"] = None if self.slope_ci is None else [float(v) for v in self.slope_ci]
        return d


def _table_and_levels(values: np.ndarray, f5d_N: Sequence[float], what: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(values, dtype=float)
    x = np.asarray(f5d_N, dtype=float)
    if v.ndim != 2 or x.shape != (v.shape[1],):
        raise IsotonicError(f"{what} needs a (n_subjects, n_sets) table and n_sets f5d levels, got {v.shape} and {x.shape}")
    if not np.all(np.isfinite(x)):
        raise IsotonicError(f"{what}: every set needs a finite f5d, got {x.tolist()}")
    return v, x


def mixed_slope(values: np.ndarray, f5d_N: Sequence[float]) -> MixedSlope:
    """Slope of normalised EMG on f5d from a linear mixed model (statsmodels ``MixedLM``, REML).

    ``y_ij = (b0 + u0_i) + (b1 + u1_i) * f5d_j + e_ij`` with ``(u0_i, u1_i)`` normal with an
    unstructured 2x2 covariance and ``e_ij`` normal, independent. Unlike a line through the cohort
    means it weighs every subject's data, and unlike the per-set tests it uses the known spacing
    of the force levels. Assumes linearity in f5d and normal random effects and residuals.

    The slope is tested with t on ``n_subjects - 1`` degrees of freedom (the containment df of a
    slope that varies between subjects), not statsmodels' normal z: the slope's variance is
    dominated by the between-subject variance of the slopes, estimated from n subjects. For
    complete balanced data this is exactly the Satterthwaite and Kenward–Roger df, and the test
    equals `subject_slope_test`; with z, a no-effect design of 4 subjects would reject far more
    often than 5 % (statsmodels' z p-value is kept as ``p_wald_z``).

    Parameters
    ----------
    values : ndarray, shape (n_subjects, n_sets)
        Per-subject values (NaN where missing).
    f5d_N : sequence of float, shape (n_sets,)
        Desired RF force of each set, N.

    Returns
    -------
    MixedSlope
        Never raises for a model that cannot be fitted: ``converged=False`` with the reason.
    """
    from statsmodels.regression.mixed_linear_model import MixedLM

    v, x = _table_and_levels(values, f5d_N, "the mixed model")
    rows, cols = np.nonzero(np.isfinite(v))
    y, xs = v[rows, cols], x[cols]
    n_s, n_obs = int(np.unique(rows).size), int(y.size)

    def failed(reason: str) -> MixedSlope:
        return MixedSlope(n_s, n_obs, False, note=reason)

    if n_s < 2:
        return failed(f"{n_s} subject(s) with data; a random slope per subject needs at least 2")
    if np.ptp(xs) == 0:
        return failed("every value is at the same f5d; no slope")
    if n_obs <= 6:  # 2 fixed effects + 3 random-effects (co)variances + the residual variance
        return failed(f"{n_obs} values; the model has 6 parameters")
    sy = float(y.std())
    if sy == 0:
        return failed("no spread in the values")
    # Work in units where the parameters are of order one: f5d centred on its mean and in 100 N,
    # the values divided by their SD. Unscaled, the random-slope variance is ~1e-8 and L-BFGS stops
    # far from the optimum. Everything is converted back below; p-values are unchanged.
    x0, xu = float(xs.mean()), 100.0
    X = np.column_stack([np.ones_like(xs), (xs - x0) / xu])
    model = MixedLM(y / sy, X, groups=rows, exog_re=X)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = model.fit(reml=True, method=["lbfgs", "powell"], start_params=_moment_start(y / sy, X, rows))
            # Standard errors are computed lazily: inside, so that their warnings are caught too.
            fe, bse = np.asarray(res.fe_params), np.asarray(res.bse_fe)
            cov_re = np.asarray(res.cov_re, dtype=float)
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError) as exc:
            return failed(f"the REML fit failed: {type(exc).__name__}: {exc}")
    messages = [str(w.message).split("\n")[0] for w in caught]
    if not res.converged:
        why = "; ".join(dict.fromkeys(m for m in messages if "boundary" not in m)) or "the optimiser stopped before convergence"
        return failed(f"the REML optimiser did not converge ({why})")
    if not (np.all(np.isfinite(fe)) and np.isfinite(bse[1]) and bse[1] > 0):
        return failed("the slope's standard error is not finite (singular information matrix)")
    # Values on the line exactly (no residual variation; y has unit SD here): the likelihood grows
    # without bound as the residual variance goes to zero, so no variance, and no standard error,
    # is estimated. statsmodels 0.15 reports such a fit as converged (p ~ 1e-48); 0.14 did not.
    if not float(res.scale) > 1e-12:
        return failed("the values lie exactly on the model's lines (no residual variation): its variances cannot be estimated")
    df = n_s - 1
    t = float(fe[1] / bse[1])
    ci = sps.t.interval(CI_LEVEL, df, loc=float(fe[1]), scale=float(bse[1]))
    var0, var1 = max(float(cov_re[0, 0]), 0.0), max(float(cov_re[1, 1]), 0.0)
    boundary = any("boundary" in m for m in messages) or min(var0, var1) <= 1e-8
    notes = []
    if boundary:
        notes.append("singular fit: a random-effects variance is estimated at (or near) zero")
    return MixedSlope(
        n_subjects=n_s,
        n_obs=n_obs,
        converged=True,
        slope_per_N=float(fe[1]) * sy / xu,
        slope_ci=(float(ci[0]) * sy / xu, float(ci[1]) * sy / xu),
        se_per_N=float(bse[1]) * sy / xu,
        df=df,
        p=float(2.0 * sps.t.sf(abs(t), df)),
        p_one_tailed=float(sps.t.sf(t, df)),
        p_wald_z=_none_if_nan(np.asarray(res.pvalues)[1]),
        intercept=(float(fe[0]) - float(fe[1]) * x0 / xu) * sy,
        sd_intercept=math.sqrt(var0) * sy,
        sd_slope_per_N=math.sqrt(var1) * sy / xu,
        corr_intercept_slope=float(cov_re[0, 1] / math.sqrt(var0 * var1)) if var0 > 0 and var1 > 0 else None,
        residual_sd=math.sqrt(float(res.scale)) * sy,
        boundary=boundary,
        note="; ".join(notes),
    )


def _moment_start(y: np.ndarray, X: np.ndarray, groups: np.ndarray):
    """Starting values for the REML optimiser from per-subject least squares (moment estimates).

    Fixed effects: the mean of the subjects' own (intercept, slope); random-effects covariance:
    the covariance of those minus the part the residual noise explains, ``s2 * mean((X_i'X_i)^-1)``,
    made positive definite. From statsmodels' default start (identity covariance) the optimisers
    need many iterations when a variance is near zero, as in a small no-effect cohort, and
    sometimes stop unconverged; ``bench/stats.py`` measures this start against statsmodels' plain
    fit: 2-4x faster, converged where the plain fit failed in 3 of 20 cohorts of 4 subjects, at an
    equal or higher REML likelihood in every cohort. None (statsmodels' default start) when fewer
    than 2 subjects have a line of their own.
    """
    from statsmodels.regression.mixed_linear_model import MixedLMParams

    coefs, inv_xtx, ss, dof = [], [], 0.0, 0
    for g in np.unique(groups):
        sel = groups == g
        Xi, yi = X[sel], y[sel]
        if Xi.shape[0] < 2 or np.ptp(Xi[:, 1]) == 0:
            continue
        b = np.linalg.lstsq(Xi, yi, rcond=None)[0]
        coefs.append(b)
        inv_xtx.append(np.linalg.inv(Xi.T @ Xi))
        ss += float(np.sum((yi - Xi @ b) ** 2))
        dof += Xi.shape[0] - 2
    if len(coefs) < 2:
        return None
    B = np.array(coefs)
    s2 = ss / dof if dof > 0 and ss > 0 else float(np.var(y)) * 1e-2
    D = np.cov(B, rowvar=False) - s2 * np.mean(inv_xtx, axis=0)
    w, U = np.linalg.eigh((D + D.T) / 2)
    D = (U * np.maximum(w, 1e-3 * s2)) @ U.T
    if not np.all(np.isfinite(D)):
        return None
    return MixedLMParams.from_components(fe_params=B.mean(axis=0), cov_re=D / s2)  # statsmodels' cov_re is relative to the scale


@dataclass(frozen=True)
class SlopeTest:
    """One-sample t-test of the subjects' own least-squares slopes (summary-statistics route).

    Attributes
    ----------
    n : int
        Subjects used (those with every set).
    n_dropped : int
    slope_per_N : float or None
        Mean of the subjects' slopes, per N.
    slope_ci : (float, float) or None
        95 % t-interval, ``n - 1`` df.
    se_per_N, t, df, p, p_one_tailed :
        ``p`` two-sided; ``p_one_tailed`` for H1: slope > 0.
    note : str
    """

    n: int
    n_dropped: int
    slope_per_N: float | None = None
    slope_ci: tuple[float, float] | None = None
    se_per_N: float | None = None
    t: float | None = None
    df: int | None = None
    p: float | None = None
    p_one_tailed: float | None = None
    note: str = ""
    method: str = "per-subject least-squares slopes of EMG on f5d, one-sample t-test (summary statistics)"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["slope_ci"] = None if self.slope_ci is None else [float(v) for v in self.slope_ci]
        return d


def subject_slope_test(values: np.ndarray, f5d_N: Sequence[float]) -> SlopeTest:
    """The cohort slope of EMG on f5d by the summary-statistics route (fast, cannot fail to converge).

    One least-squares line per subject (``numpy.polyfit`` on all subjects at once), then
    ``scipy.stats.ttest_1samp`` of the slopes. With every subject at the same f5d levels (complete
    cases), this is the random-intercept-and-slope model's estimate and standard error whenever
    its random-effects covariance is not on the boundary (Holmes & Friston 1998); the reference
    distribution is t with ``n - 1`` df.

    Parameters
    ----------
    values : ndarray, shape (n_subjects, n_sets)
    f5d_N : sequence of float, shape (n_sets,)

    Returns
    -------
    SlopeTest
    """
    v, x = _table_and_levels(values, f5d_N, "the slope test")
    keep = np.all(np.isfinite(v), axis=1)
    c = v[keep]
    n, dropped = int(c.shape[0]), int((~keep).sum())
    if x.size < 2 or np.ptp(x) == 0:
        return SlopeTest(n, dropped, note="fewer than 2 distinct f5d levels; no slope")
    if n < 2:
        return SlopeTest(n, dropped, note=f"{n} subject(s) with every set; the test needs 2")
    slopes = np.polyfit(x, c.T, 1)[0]
    mean = float(slopes.mean())
    if np.ptp(slopes) == 0:
        return SlopeTest(n, dropped, mean, (mean, mean), 0.0, df=n - 1, note="every subject has the same slope; t is undefined")
    r = sps.ttest_1samp(slopes, 0.0)
    ci = r.confidence_interval(CI_LEVEL)
    return SlopeTest(
        n,
        dropped,
        mean,
        (float(ci.low), float(ci.high)),
        float(slopes.std(ddof=1) / math.sqrt(n)),
        float(r.statistic),
        n - 1,
        float(r.pvalue),
        float(sps.t.sf(r.statistic, n - 1)),
    )


# --------------------------------------------------------------------------------------------
# The paper-literal alternative: unpaired Welch tests


@dataclass(frozen=True)
class WelchTest:
    """One-tailed unpaired Welch t-test of H1: mean(b) > mean(a) (unequal variances).

    ``df`` is the Welch–Satterthwaite degrees of freedom.
    """

    n_a: int
    n_b: int
    mean_diff: float | None
    t: float | None
    df: float | None
    p_one_tailed: float | None
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def welch_ttest(a: Sequence[float | None], b: Sequence[float | None]) -> WelchTest:
    """Unpaired one-tailed Welch test that ``b`` exceeds ``a`` (``scipy.stats.ttest_ind``).

    The paper-literal reading of the paper's "compared ... with t-tests": it treats the two sets as
    independent samples, so the between-subject spread of the EMG level counts as noise. Reported
    beside the paired tests for comparison, never instead of them.

    Parameters
    ----------
    a, b : sequence of float or None
        The two samples; missing values are left out of each separately.
    """
    aa, bb = _finite(a), _finite(b)
    na, nb = int(aa.size), int(bb.size)
    diff = float(bb.mean() - aa.mean()) if na and nb else None
    if na < 2 or nb < 2:
        return WelchTest(na, nb, diff, None, None, None, f"{na} and {nb} value(s); each sample needs 2")
    if np.ptp(aa) == 0 and np.ptp(bb) == 0:
        return WelchTest(na, nb, diff, None, None, None, "no spread in either sample; t is undefined")
    r = sps.ttest_ind(bb, aa, equal_var=False, alternative="greater")
    return WelchTest(na, nb, diff, float(r.statistic), float(r.df), float(r.pvalue))


def adjacent_welch_tests(labels: Sequence[str], values: np.ndarray) -> list[tuple[str, str, WelchTest]]:
    """Unpaired one-tailed Welch tests between adjacent sets (see `welch_ttest`).

    Parameters
    ----------
    labels : sequence of str, shape (n_sets,)
    values : ndarray, shape (n_subjects, n_sets)
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2 or v.shape[1] != len(labels):
        raise IsotonicError(f"values must be (n_subjects, {len(labels)}), got {v.shape}")
    return [(labels[i], labels[i + 1], welch_ttest(v[:, i], v[:, i + 1])) for i in range(len(labels) - 1)]


# --------------------------------------------------------------------------------------------
# The constant-torque benchmark at one f5d


@dataclass(frozen=True)
class BenchmarkStatistics:
    """The cohort's benchmark at one f5d (see `benchmark_statistics`)."""

    rmsd_proposed: Summary
    rmsd_constant: Summary
    reduction: Summary
    reduction_ci: tuple[float, float] | None
    test: PairedTest


def benchmark_statistics(
    rmsd_proposed: Sequence[float | None],
    rmsd_constant: Sequence[float | None],
    reduction: Sequence[float | None],
) -> BenchmarkStatistics:
    """Proposed method against constant torque at one f5d, from per-subject values.

    Parameters
    ----------
    rmsd_proposed, rmsd_constant : sequence of float or None, shape (n_subjects,)
        RMS deviation of each subject's binned normalised EMG (fraction of MVC) in the proposed
        set and in the constant-torque set at the same f5d.
    reduction : sequence of float or None, shape (n_subjects,)
        ``1 - rmsd_proposed / rmsd_constant`` per subject (over the bins valid in both sets).

    Returns
    -------
    BenchmarkStatistics
        Summaries, the 95 % CI of the mean reduction, and the paired one-tailed test of
        H1: rmsd_constant > rmsd_proposed (`paired_ttest`; significant benchmark = its
        ``p_one_tailed`` below the level).
    """
    return BenchmarkStatistics(
        summarize(rmsd_proposed),
        summarize(rmsd_constant),
        summarize(reduction),
        mean_ci(reduction),
        paired_ttest(rmsd_proposed, rmsd_constant),
    )


# --------------------------------------------------------------------------------------------
# Everything on one table


@dataclass(frozen=True)
class SetStatistics:
    """The statistics of one per-subject-per-set table (see `set_statistics`)."""

    labels: tuple[str, ...]
    f5d_N: tuple[float, ...]
    summaries: tuple[Summary, ...]
    means_ci: tuple[tuple[float, float] | None, ...]
    fit: LinearFit
    fit_subject_level: LinearFit
    adjacent: tuple[tuple[str, str, PairedTest], ...]
    adjacent_p_holm: tuple[float | None, ...]
    welch: tuple[tuple[str, str, WelchTest], ...]
    welch_p_holm: tuple[float | None, ...]
    anova: RMAnova
    slopes: SlopeTest
    mixed: MixedSlope | None = None


def set_statistics(
    values: np.ndarray,
    f5d_N: Sequence[float],
    labels: Sequence[str] | None = None,
    *,
    mixed_model: bool = True,
) -> SetStatistics:
    """All cohort statistics of a per-subject-per-set table, from arrays (no files).

    Parameters
    ----------
    values : ndarray, shape (n_subjects, n_sets)
        E.g. each subject's mean normalised EMG per set (fraction of MVC), NaN where missing;
        columns in increasing f5d.
    f5d_N : sequence of float, shape (n_sets,)
        Desired RF force of each set, N.
    labels : sequence of str, optional
        Set labels (default ``set1`` ... ``setK``).
    mixed_model : bool
        Fit the REML mixed model (10-30 ms of CPU for 4-40 subjects x 5 sets; everything else
        together about 20 ms, most of it pingouin's RM-ANOVA). A power sweep may skip it and use
        `SetStatistics.slopes`, which equals it for complete balanced data away from the
        boundary (see `subject_slope_test`).

    Returns
    -------
    SetStatistics
        Means with SD and 95 % CI per set; the line through the set means (R²) and through every
        subject's points; paired one-tailed adjacent tests with Holm-adjusted p; the unpaired
        Welch alternative, also Holm-adjusted; the RM-ANOVA; the slope tests.
    """
    v, x = _table_and_levels(values, f5d_N, "the set statistics")
    k = v.shape[1]
    labels = tuple(labels) if labels is not None else tuple(f"set{j + 1}" for j in range(k))
    if len(labels) != k:
        raise IsotonicError(f"{len(labels)} labels for {k} sets")
    summaries = tuple(summarize(v[:, j]) for j in range(k))
    fit = linear_fit(x, [s.mean for s in summaries])
    fit_all = linear_fit(np.repeat(x[None, :], v.shape[0], axis=0).ravel(), v.ravel())
    adjacent = tuple(adjacent_set_tests(labels, v))
    welch = tuple(adjacent_welch_tests(labels, v))
    return SetStatistics(
        labels=labels,
        f5d_N=tuple(float(f) for f in x),
        summaries=summaries,
        means_ci=tuple(mean_ci(v[:, j]) for j in range(k)),
        fit=fit,
        fit_subject_level=fit_all,
        adjacent=adjacent,
        adjacent_p_holm=tuple(holm([t.p_one_tailed for _, _, t in adjacent])),
        welch=welch,
        welch_p_holm=tuple(holm([t.p_one_tailed for _, _, t in welch])),
        anova=rm_anova(v),
        slopes=subject_slope_test(v, x),
        mixed=mixed_slope(v, x) if mixed_model else None,
    )
