"""Given-data sensitivity indices over the study points of a sweep (hand-written).

:func:`sensitivity_table`: first-order indices over the study points of the grid,
random, LHS and Sobol sweeps. SALib's estimators are in
:mod:`asal_batch.study.salib` (Sobol' indices of a ``method = "saltelli"``
design, given-data indices over the episodes); this module keeps only what
SALib (>= 1.6) has no counterpart for. The point-level estimator below: a grid's factors may be text or booleans, which
SALib's given-data estimators (numbers only) cannot take; a grid level must be
its own class, where SALib cuts equal-count rank classes (2 classes at 12
points); and a dozen points need the bias correction and permutation chance
level below, where SALib's bootstrap interval does not tell an effect from
chance. SALib has no regression coefficients (SRC) either.

The point-level indices are *given-data* estimates: they use the points as they
are, with no pick-freeze points of a designed scheme (Saltelli's or Jansen's).

First-order index (the correlation ratio, or Pearson's eta squared)::

    S_i = Var(E[Y | X_i]) / Var(Y)

estimated by partitioning the points into classes of ``X_i`` and comparing the
between-class variance of the class means of ``Y`` with the total variance of
``Y`` (Plischke, Borgonovo & Smith 2013, "Global sensitivity measures from given
data", Eur. J. Oper. Res. 226:536-550). The classes are:

* the distinct values of ``X_i`` when it is categorical, boolean, numeric with
  at most ``bins`` distinct values, or declared ``discrete`` (a grid factor: every
  level is one class, and for a balanced grid the raw ratio is the exact
  variance decomposition of the points);
* otherwise ``bins`` classes of (nearly) equal count, cut at the quantiles of
  ``X_i`` (the sampled methods, where every point has its own value).

With ``B`` classes and ``n`` points the raw ratio is biased upward: even a factor
that does nothing "explains" about ``(B - 1) / (n - 1)`` of pure noise. The
default estimate therefore subtracts that expected chance share (the epsilon
squared of one-way analysis of variance, Kelley 1935)::

    S_i = (SS_between - (B - 1) * SS_within / (n - B)) / SS_total

clipped to [0, 1]; the raw ratio is reported beside it.

Standardized regression coefficients (SRC) are the cross-check: the coefficients
of a least-squares fit of ``Y`` on the factors, each scaled by
``std(X_j) / std(Y)``. When the fit's ``R^2`` is near 1 the model is nearly
linear and ``SRC_j^2`` approximates ``S_j``; a large ``S_j`` with a small
``SRC_j^2`` says the dependence is non-linear or non-monotone. Categorical factors
with two levels enter the regression as 0/1; with more levels they have no single
coefficient (``NaN``).

With the few points of a typical sweep (a dozen to a few dozen) an index of a
factor that does nothing scatters widely about zero. :func:`permutation_test` gives
the yardstick: the 95th percentile of the index after the factor values are
randomly permuted against the outputs (the chance level), and the share of
permutations that reach the observed index (the p-value of "no dependence").
An index below its chance level is not told apart from noise by this sweep.
The class means of one factor also carry the effects of all the others as noise,
while the regression fits every factor at once: with a dozen points a strong
factor's ``S1`` can fall below its chance level while its ``SRC`` (with a high
``R^2``) is clear. More points, not a cleverer estimator, settle such a case.

Indices are undefined when ``Y`` does not vary across the points (every point
succeeded in every episode, for example): they are ``NaN`` then, and
:func:`sensitivity_table` says so in its ``note`` column.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import re
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd

#: Largest number of quantile classes used by default: beyond about ten the class
#: means of a few hundred points are themselves mostly noise.
MAX_DEFAULT_BINS = 10
#: Fewest classes: one class explains nothing.
MIN_BINS = 2
#: Level of the permutation test behind ``above_chance``.
SIGNIFICANCE = 0.05


def default_bins(n: int) -> int:
    """The default number of quantile classes for ``n`` points: about ``sqrt(n)``.

    ``sqrt(n)`` balances the two errors of the binned estimator (few classes miss
    structure inside a class; many classes leave few points per class mean); it
    is the usual choice for given-data estimators (Plischke et al. 2013).

    Args:
        n: Number of points.

    Returns:
        ``round(sqrt(n))`` clipped to ``[MIN_BINS, MAX_DEFAULT_BINS]``.
    """
    return int(min(MAX_DEFAULT_BINS, max(MIN_BINS, round(math.sqrt(max(n, 1))))))


def is_numeric(x) -> bool:
    """True when ``x`` holds numbers that can be ordered and regressed on (not bools).

    Args:
        x: A sequence or array of factor values.
    """
    s = pd.Series(x)
    return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)


def classes(x, bins: int | None = None, discrete: bool = False) -> np.ndarray:
    """Class labels ``0..B-1`` of the points for the conditional means of :func:`first_order_index`.

    Args:
        x: Factor values, one per point (numbers, strings or bools).
        bins: Number of quantile classes for a numeric factor with more distinct
            values than this; ``None`` for :func:`default_bins`.
        discrete: Give every distinct value its own class whatever their number
            (the levels of a grid factor).

    Returns:
        Integer labels, one per point. A categorical or ``discrete`` factor, or a
        numeric one with at most ``bins`` distinct values, gets one class per
        distinct value; otherwise the points are cut into ``bins`` classes of
        nearly equal count in the order of ``x`` (ties kept in one class).

    Raises:
        ValueError: When ``x`` is empty, holds missing values, or ``bins < 2``.
    """
    s = pd.Series(x).reset_index(drop=True)
    if len(s) == 0:
        raise ValueError("no points to classify")
    if s.isna().any():
        raise ValueError("factor values must not be missing (NaN/None)")
    n_bins = default_bins(len(s)) if bins is None else int(bins)
    if n_bins < MIN_BINS:
        raise ValueError(f"bins = {bins!r}: at least {MIN_BINS} classes are needed")
    if discrete or not is_numeric(s) or s.nunique() <= n_bins:
        return pd.factorize(s, sort=True)[0].astype(int)
    # Ranks, not values: equal-count classes whatever the distribution of x. "dense"
    # ranks keep tied values together, so a tie never straddles two classes.
    ranks = s.rank(method="dense").to_numpy() - 1.0
    n_distinct = ranks.max() + 1.0
    labels = np.floor(ranks * n_bins / n_distinct).astype(int)
    return pd.factorize(labels, sort=True)[0].astype(int)


def first_order_index(x, y, bins: int | None = None, bias_correct: bool = True, discrete: bool = False) -> float:
    """First-order sensitivity index ``S = Var(E[Y|X]) / Var(Y)`` from given data.

    Args:
        x: Factor values, one per point (see :func:`classes`).
        y: Output values, one per point (finite numbers).
        bins: Quantile classes for a continuous factor (``None``: about ``sqrt(n)``).
        bias_correct: Subtract the share that ``B`` classes explain by chance
            (epsilon squared); ``False`` gives the raw correlation ratio.
        discrete: One class per distinct value of ``x`` (see :func:`classes`).

    Returns:
        The index in [0, 1], or ``NaN`` when ``y`` does not vary or every point is
        its own class (nothing is left to estimate the noise from).

    Raises:
        ValueError: When ``x`` and ``y`` differ in length, ``y`` is not finite, or
            ``x`` is invalid (see :func:`classes`).
    """
    y = np.asarray(y, float)
    labels = classes(x, bins, discrete)
    if y.shape != labels.shape:
        raise ValueError(f"x has {labels.size} values but y has {y.size}")
    if not np.all(np.isfinite(y)):
        raise ValueError("output values must be finite numbers")
    n, b = y.size, int(labels.max()) + 1
    ss_total = float(np.sum((y - y.mean()) ** 2))
    # A spread at the level of float rounding is no variance to decompose.
    if ss_total <= 1e-24 * max(1.0, float(np.sum(y * y))):
        return math.nan
    counts = np.bincount(labels, minlength=b).astype(float)
    means = np.bincount(labels, weights=y, minlength=b) / counts
    ss_between = float(np.sum(counts * (means - y.mean()) ** 2))
    if not bias_correct:
        return float(np.clip(ss_between / ss_total, 0.0, 1.0))
    if n <= b:
        return math.nan
    ss_within = ss_total - ss_between
    s = (ss_between - (b - 1) * ss_within / (n - b)) / ss_total
    return float(np.clip(s, 0.0, 1.0))


#: Permutations of the chance level and p-value: enough that the 5 % level is
#: resolved to about +/-0.5 % (binomial standard error at 2000 draws).
N_PERMUTATIONS = 2000
#: Permutations evaluated per matrix product (bounds memory for large sweeps).
_PERMUTATION_CHUNK = 250


def _permuted_indices(labels: np.ndarray, y: np.ndarray, n_permutations: int, seed: int) -> np.ndarray:
    """Bias-corrected indices of ``y`` randomly permuted against fixed classes."""
    rng = np.random.default_rng(seed)
    m, b = y.size, int(labels.max()) + 1
    onehot = np.zeros((m, b))
    onehot[np.arange(m), labels] = 1.0
    counts = onehot.sum(axis=0)
    ybar = y.mean()
    ss_total = float(np.sum((y - ybar) ** 2))
    out = []
    for start in range(0, n_permutations, _PERMUTATION_CHUNK):
        k = min(_PERMUTATION_CHUNK, n_permutations - start)
        yp = y[np.argsort(rng.random((k, m)), axis=1)]
        means = (yp @ onehot) / counts
        ss_between = np.sum(counts * (means - ybar) ** 2, axis=1)
        out.append((ss_between - (b - 1) * (ss_total - ss_between) / (m - b)) / ss_total)
    return np.clip(np.concatenate(out), 0.0, 1.0)


def permutation_test(x, y, bins: int | None = None, n_permutations: int = N_PERMUTATIONS,
                     quantile: float = 0.95, seed: int = 0, discrete: bool = False) -> tuple[float, float]:
    """What an irrelevant factor reaches by chance, and how often it beats the observed index.

    The factor's values are permuted at random against the outputs, which keeps
    both distributions and breaks any dependence ("no dependence" is the null
    hypothesis); the bias-corrected index is recomputed for each permutation.

    Args:
        x: Factor values, one per point.
        y: Output values, one per point.
        bins: As for :func:`first_order_index`.
        n_permutations: Random permutations.
        quantile: Quantile of the permuted indices returned as the chance level
            (0.95: the yardstick of a one-sided test at the 5 % level).
        seed: Seed of the permutations, so a report is reproducible.
        discrete: One class per distinct value of ``x`` (see :func:`classes`).

    Returns:
        ``(chance_level, p_value)``: the ``quantile`` of the permuted indices, and
        ``(1 + #{permuted >= observed}) / (1 + n_permutations)``; both ``NaN`` when
        the index itself is undefined.
    """
    y = np.asarray(y, float)
    observed = first_order_index(x, y, bins, discrete=discrete)
    if math.isnan(observed) or n_permutations < 1:
        return math.nan, math.nan
    # Classes depend on x alone: permuting y against fixed classes is the same test.
    labels = classes(x, bins, discrete)
    null = _permuted_indices(labels, y, n_permutations, seed)
    # A permutation that reproduces the observed classes gives the same index up to
    # rounding (another summation order): count it as reaching the observed value.
    tol = 1e-9 * max(1.0, abs(observed))
    p = (1.0 + float(np.sum(null >= observed - tol))) / (1.0 + n_permutations)
    return float(np.quantile(null, quantile)), p


def chance_level(x, y, bins: int | None = None, n_permutations: int = N_PERMUTATIONS, quantile: float = 0.95,
                 seed: int = 0, discrete: bool = False) -> float:
    """The index an irrelevant factor reaches by chance: a permutation quantile.

    Args:
        x: Factor values, one per point.
        y: Output values, one per point.
        bins: As for :func:`first_order_index`.
        n_permutations: Random permutations of ``x`` against ``y``.
        quantile: Quantile of the permuted indices to return.
        seed: Seed of the permutations.
        discrete: One class per distinct value of ``x`` (see :func:`classes`).

    Returns:
        The chance level of :func:`permutation_test` (``NaN`` when the index is undefined).
    """
    return permutation_test(x, y, bins, n_permutations, quantile, seed, discrete)[0]


def _design(factors: pd.DataFrame) -> tuple[np.ndarray, list[bool]]:
    """Columns of the regression design; which factors got one."""
    cols, used = [], []
    for name in factors.columns:
        s = factors[name]
        if is_numeric(s):
            cols.append(s.to_numpy(float))
            used.append(True)
        elif s.nunique() == 2:
            cols.append((s == sorted(s.unique(), key=str)[1]).to_numpy(float))
            used.append(True)
        else:
            used.append(False)
    x = np.column_stack(cols) if cols else np.empty((len(factors), 0))
    return x, used


def standardized_regression_coefficients(factors: pd.DataFrame, y) -> tuple[pd.Series, float]:
    """Standardized regression coefficients of ``y`` on the factors, and the fit's ``R^2``.

    Args:
        factors: One column per factor, one row per point. Numeric columns enter
            as they are, two-level categorical columns as 0/1 (the later level in
            sorted order is 1); others get ``NaN``.
        y: Output values, one per point.

    Returns:
        ``(src, r2)``: the coefficient of each factor scaled by
        ``std(X_j) / std(Y)`` (``NaN`` where undefined: constant factor or
        output, too few points), and the ``R^2`` of the linear fit.

    Raises:
        ValueError: When the lengths differ or ``y`` is not finite.
    """
    y = np.asarray(y, float)
    if len(factors) != y.size:
        raise ValueError(f"factors have {len(factors)} rows but y has {y.size} values")
    if not np.all(np.isfinite(y)):
        raise ValueError("output values must be finite numbers")
    src = pd.Series(math.nan, index=list(factors.columns), dtype=float)
    x, used = _design(factors)
    sy = float(np.std(y))
    sx = np.std(x, axis=0) if x.size else np.empty(0)
    keep = sx > 0
    # A fit needs more points than coefficients (intercept included) to say anything.
    if sy <= 0 or not keep.any() or y.size <= int(keep.sum()) + 1:
        return src, math.nan
    z = (x[:, keep] - x[:, keep].mean(axis=0)) / sx[keep]
    zy = (y - y.mean()) / sy
    beta, *_ = np.linalg.lstsq(z, zy, rcond=None)
    r2 = float(1.0 - np.sum((zy - z @ beta) ** 2) / np.sum(zy ** 2))
    names = [n for n, u in zip(factors.columns, used) if u]
    kept = [n for n, k in zip(names, keep) if k]
    src[kept] = beta
    return src, r2


def sensitivity_table(points: pd.DataFrame, factors: Sequence[str], outputs: Sequence[str],
                      bins: int | None = None, discrete: Sequence[str] = (),
                      n_permutations: int = N_PERMUTATIONS, seed: int = 0) -> pd.DataFrame:
    """First-order indices and SRC of each output with respect to each factor.

    Args:
        points: One row per study point with the factor and output columns.
        factors: Factor columns (the swept EpisodeConfig fields).
        outputs: Output columns (point-level results, e.g. ``success_pct``).
            Points where an output is missing are left out for that output.
        bins: Quantile classes for continuous factors (``None``: about ``sqrt(n)``).
        discrete: Factors whose every distinct value is one class (grid factors).
        n_permutations: Permutations of :func:`permutation_test` (0 skips it: ``NaN``).
        seed: Seed of the permutations.

    Returns:
        One row per (output, factor): ``output``, ``factor``, ``points`` (used),
        ``classes`` (the number of classes of the factor), ``S1`` (bias-corrected
        first-order index), ``S1_raw`` (correlation ratio), ``S1_chance95`` and
        ``p_value`` (:func:`permutation_test`), ``above_chance`` (``p_value < 0.05``:
        the sweep tells the factor's effect apart from noise at the 5 % level),
        ``SRC``, ``SRC2``
        (its square), ``R2`` (of the output's linear fit, the same on every row of
        that output) and ``note`` (why a value is missing).

    Raises:
        ValueError: When a named column is missing from ``points``.
    """
    missing = [c for c in list(factors) + list(outputs) if c not in points.columns]
    if missing:
        raise ValueError(f"the point table lacks column(s) {', '.join(missing)}")
    rows = []
    for out in outputs:
        ok = points[out].notna() & np.isfinite(pd.to_numeric(points[out], errors="coerce"))
        sub = points.loc[ok]
        y = sub[out].to_numpy(float)
        note = ""
        if len(sub) < 3:
            note = "fewer than 3 points with this output"
        elif np.ptp(y) == 0:
            note = "output does not vary across the points"
        if note:
            src, r2 = pd.Series(math.nan, index=list(factors)), math.nan
        else:
            src, r2 = standardized_regression_coefficients(sub[list(factors)], y)
        for f in factors:
            disc = f in discrete
            s1 = s1_raw = chance = p = math.nan
            n_cls = int(classes(sub[f], bins, disc).max()) + 1 if len(sub) else 0
            why = note
            if not note and n_cls < MIN_BINS:
                why = "factor takes one value"
            elif not note:
                s1 = first_order_index(sub[f], y, bins, discrete=disc)
                s1_raw = first_order_index(sub[f], y, bins, bias_correct=False, discrete=disc)
                if n_permutations > 0:
                    chance, p = permutation_test(sub[f], y, bins, n_permutations, seed=seed, discrete=disc)
                if math.isnan(s1):
                    why = "as many classes as points"
            rows.append({"output": out, "factor": f, "points": len(sub), "classes": n_cls,
                         "S1": s1, "S1_raw": s1_raw, "S1_chance95": chance, "p_value": p,
                         "above_chance": bool(p < SIGNIFICANCE) if math.isfinite(p) else None,
                         "SRC": float(src[f]),
                         "SRC2": float(src[f]) ** 2, "R2": r2, "note": why})
    return pd.DataFrame(rows, columns=["output", "factor", "points", "classes", "S1", "S1_raw", "S1_chance95",
                                       "p_value", "above_chance", "SRC", "SRC2", "R2", "note"])
