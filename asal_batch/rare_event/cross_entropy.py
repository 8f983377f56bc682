"""Adaptive importance sampling by the cross-entropy method, Gaussian family.

The cross-entropy (CE) method (Rubinstein & Kroese 2004, *The Cross-Entropy
Method*; for reliability Kurtz & Song 2013, Struct. Saf. 42:35-44, and Geyer,
Papaioannou & Straub 2019, "Cross entropy-based importance sampling using
Gaussian densities revisited", Struct. Saf. 76:15-27) looks for the Gaussian
sampling density ``h = N(mu, Sigma)`` closest, in Kullback-Leibler divergence, to
the optimal one ``phi(u) 1[g(u) < 0] / P(F)``. Failure being rare, it steps
there through intermediate events ``{g <= gamma_t}``, ``gamma_t`` the
``rho``-quantile of the current level's g (never below 0). Each level draws
``n_per_level`` samples from the current ``h`` and refits ``h`` to the level's
elites (``g <= gamma_t``) weighted by the likelihood ratio ``W = phi / h``:

    ``mu = sum W u / sum W``,  ``sigma_i^2 = sum W (u_i - mu_i)^2 / sum W``.

When ``gamma_t`` reaches 0 the fit to the failures is the final density; a last
run of ``n_final`` samples from it gives ``p = mean(W 1[g < 0])``.

Which parameters are refitted (``covariance``): ``"mean"`` (the default) shifts
the mean and keeps ``Sigma = I``; ``"diagonal"`` also fits per-coordinate
variances. The mean shift is the default because a weighted variance from about
``rho * n_per_level`` elites is noisy and biased low, and a variance shrunk in
the many coordinates that do not matter makes the weights degenerate (Geyer et
al. 2019, §5). A full covariance is not offered for that reason: on the
parabolic limit state of the tests (d = 10, p = 1e-4) its fit collapsed to an
elite effective sample size of ~2 and underestimated p tenfold.

Shift only what the elites resolve. In the simulator's 296 latent dimensions a
weighted mean of a few dozen elites moves every coordinate by its sampling noise,
about ``1/sqrt(ESS)`` each: a shift of squared length ``d / ESS`` that carries no
information yet multiplies every likelihood ratio by about ``exp(-d / (2 ESS))``,
and one level whose weights collapse onto a single sample puts the mean on that
sample (``|mu|^2 ~ d``), after which the final run's weights are ``~exp(-d/2)``.
Seen: at a 0.25 in vee groove, five installs whose brute-force failure rates
were 1.6-5 %, the unscreened mean shift estimated 1e-90 to 3e-8. So a
coordinate keeps its fitted mean (and, with ``"diagonal"``, its variance) only
where the mean stands :func:`shift_z` of its standard errors from the prior's 0
(``se_j^2 = sum_i w_i^2 (u_ij - mu_j)^2``, normalised weights); the others stay at
the prior, ``N(0, 1)``. This is a sparse version of the dimension reduction that
Au & Beck 2003 ("Important sampling in high dimensions", Struct. Saf.
25:139-163) and Geyer et al. 2019 recommend: an IS density that differs from
the prior in a few coordinates only.

A single Gaussian covers ONE failure region. With several of comparable weight
(a series system) it finds one and misses the others, or, if they are placed
symmetrically, the weighted mean stays between them and the threshold stalls
(``|u_1| > b`` at p = 1e-4, d = 10: stalled and flagged ``reached=False`` in 93 of 100
seeds, half the probability in the rest). Use
:func:`~asal_batch.rare_event.subset_simulation` there.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from asal_batch.rare_event.monte_carlo import monte_carlo_result
from asal_batch.rare_event.result import (
    DEFAULT_CONFIDENCE,
    LevelRecord,
    LimitState,
    RareEventResult,
    check_common,
    evaluate,
    failure_set,
    lognormal_interval,
    make_result,
)

# Rubinstein & Kroese 2004 and Geyer et al. 2019 use rho in [0.01, 0.1]; 0.1
# keeps 100 elites of 1000 samples for the fit.
DEFAULT_RHO = 0.1
# Choice: 1000 samples a level, as subset simulation, so the two cost alike per level.
DEFAULT_N_PER_LEVEL = 1000
# Choice: the final run at the fitted density; at the design-point shift the
# per-sample relative variance at p = 1e-6 is about 6, so 1000 samples give a CoV of ~0.08.
DEFAULT_N_FINAL = 1000
# Choice: a mean shift moves several standard deviations a level, so 20 levels
# are far more than p >= 1e-20 needs.
DEFAULT_MAX_LEVELS = 20
DEFAULT_COVARIANCE = "mean"
COVARIANCE_MODES = ("mean", "diagonal")
# Choice: floor on fitted variances so a level whose elites collapse onto a few
# weighted points cannot make h singular.
MIN_VARIANCE = 1e-6
# Choice: a threshold that has not fallen below its best for this many levels in
# a row will not reach 0 (the density is stuck); stop rather than spend the
# remaining levels' episodes.
STALL_LEVELS = 3
MAX_RHO = 0.5
# Choice: an importance-sampling estimate whose failure terms W 1[g < 0] have an
# effective sample size below this rests on a handful of samples: flagged unreliable.
MIN_EFFECTIVE_FAILURES = 10.0
# Choice: a coordinate's fitted mean is kept when it lies z standard errors from the
# prior's 0, z the two-sided 1 - 1/d normal quantile (Bonferroni): of d coordinates
# that carry only noise, one is shifted on average (z = 1.96 at d = 20, 2.93 at 296).
SHIFT_FALSE_PASSES = 1.0


def cross_entropy(g: LimitState, d: int, *, rho: float = DEFAULT_RHO,
                  n_per_level: int = DEFAULT_N_PER_LEVEL, n_final: int = DEFAULT_N_FINAL,
                  max_levels: int = DEFAULT_MAX_LEVELS, covariance: str = DEFAULT_COVARIANCE,
                  seed: int | None = 0, batch_size: int | None = None,
                  confidence: float = DEFAULT_CONFIDENCE) -> RareEventResult:
    """Estimate ``P(g(u) < 0)`` for ``u ~ N(0, I_d)`` by cross-entropy importance sampling.

    The estimate is a pure function of ``(g, d, options, seed)``: all randomness
    comes from ``numpy.random.default_rng(seed)`` in a fixed order. Each level is
    one batched call of ``g`` (split by ``batch_size``).

    The final run's CoV is the sample standard deviation of ``W 1[g < 0]`` over
    ``sqrt(n_final) p``; the interval is lognormal with that CoV
    (:func:`~asal_batch.rare_event.result.lognormal_interval`). An estimate whose
    weighted failure terms have an effective sample size below
    :data:`MIN_EFFECTIVE_FAILURES` is returned with ``reliable=False`` and a note. The adaptive
    levels are not counted into the estimate (they only choose ``h``), but their
    evaluations are counted in ``evaluations``.

    Edge cases: if the first level (``h = N(0, I)``, i.e. plain Monte Carlo) already
    has at least ``rho * n_per_level`` failures, the plain Monte Carlo estimate is
    returned with its Clopper-Pearson interval. If ``max_levels`` levels pass
    without ``gamma_t`` reaching 0, the result has ``reached=False`` and
    ``p_fail`` is the last level's importance-sampling estimate of
    ``P(g <= gamma_t)``, an upper bound, with ``ci_low = 0``; no final run is made.
    The same if the threshold stalls (``STALL_LEVELS`` levels without a new lowest
    value), which is how CE fails on symmetric failure regions.

    Args:
        g: Batched limit state, ``(N, d) -> (N,)``, failure where negative.
        d: Latent dimension.
        rho: Elite fraction: the quantile of each intermediate threshold, in (0, 0.5].
        n_per_level: Samples per adaptive level; ``rho * n_per_level >= 1``.
        n_final: Samples of the final importance-sampling run, >= 2.
        max_levels: Most adaptive levels, the first (at ``N(0, I)``) included.
        covariance: ``"mean"`` or ``"diagonal"`` (see the module notes).
        seed: Seed of the numpy Generator.
        batch_size: Largest rows per call of ``g`` (None: one call a level).
        confidence: Two-sided level of the interval.

    Returns:
        A :class:`~asal_batch.rare_event.RareEventResult` with
        ``method="cross_entropy"``; each level records its threshold, every
        sample's g, its evaluations, its estimate of ``P(g <= gamma_t)`` and, in
        ``info``, the sampling density's mean and standard deviations and the
        elites' effective sample size. The last record is the final run.

    Raises:
        ValueError: On invalid options or a malformed ``g``.
    """
    n_elite = _check_options(d, rho, n_per_level, n_final, max_levels, batch_size, confidence,
                             covariance)
    n, d = int(n_per_level), int(d)
    options = {"rho": rho, "n_per_level": n, "n_final": int(n_final), "max_levels": int(max_levels),
               "covariance": covariance, "batch_size": batch_size}
    rng = np.random.default_rng(seed)
    mean, chol = np.zeros(d), np.eye(d)
    evaluated_u, evaluated_g, levels, evaluations = [], [], [], 0
    best, stalled = math.inf, 0
    for level in range(int(max_levels)):
        # Level 0 draws exactly monte_carlo(g, d, n, seed)'s samples (h = N(0, I)).
        u = rng.standard_normal((n, d)) if level == 0 else _sample(rng, mean, chol, n)
        gv = evaluate(g, u, batch_size)
        evaluations += n
        if level == 0 and int((gv < 0).sum()) >= n_elite:
            note = f"the first level had >= rho * n_per_level = {n_elite} failures: plain Monte Carlo"
            return monte_carlo_result("cross_entropy", u, gv, confidence=confidence, seed=seed,
                                      options=options, notes=[note])
        evaluated_u.append(u)
        evaluated_g.append(gv)
        threshold = max(float(np.sort(gv)[n_elite - 1]), 0.0)
        log_w = _log_ratio(u, mean, chol)
        inside = gv <= threshold
        p_level, cov_level = _is_estimate(log_w, inside)
        info = {"mean": mean.copy(), "std": np.sqrt(np.einsum("ij,ij->i", chol, chol))}
        stalled = 0 if threshold < best else stalled + 1
        best = min(best, threshold)
        if threshold > 0 and (level == int(max_levels) - 1 or stalled >= STALL_LEVELS):
            levels.append(LevelRecord(threshold, gv, n, p_level, info))
            why = (f"max_levels = {max_levels} reached" if stalled < STALL_LEVELS else
                   f"the threshold stalled ({STALL_LEVELS} levels without falling below {best:.4g})")
            note = (f"{why} at threshold {threshold:.4g} > 0: p_fail is an estimate of "
                    "P(g <= threshold), an upper bound of the failure probability")
            low, high = lognormal_interval(p_level, cov_level, confidence)
            notes, reliable = _weight_check([note], log_w, inside)
            return make_result("cross_entropy", p_level, cov_level, (0.0, high), evaluations, levels,
                               failure_set(evaluated_u, evaluated_g, d), None, reached=False,
                               confidence=confidence, d=d, seed=seed, options=options, notes=notes,
                               reliable=reliable)
        mean, chol, ess = _refit(u[inside], log_w[inside], covariance)
        info["elite_ess"] = ess
        levels.append(LevelRecord(threshold, gv, n, p_level, info))
        if threshold <= 0:
            break

    # The final importance-sampling run at the density fitted to the failures.
    u = _sample(rng, mean, chol, int(n_final))
    gv = evaluate(g, u, batch_size)
    evaluations += int(n_final)
    evaluated_u.append(u)
    evaluated_g.append(gv)
    log_w = _log_ratio(u, mean, chol)
    fails = gv < 0
    p, cov = _is_estimate(log_w, fails)
    levels.append(LevelRecord(0.0, gv, int(n_final), p, {
        "mean": mean.copy(), "std": np.sqrt(np.einsum("ij,ij->i", chol, chol)),
        "failures": int(fails.sum())}))
    notes = [] if fails.any() else ["the final run found no failure: p_fail = 0 is not an estimate"]
    notes, reliable = _weight_check(notes, log_w, fails)
    mean_failure = None
    if fails.any():
        w = np.exp(log_w[fails] - log_w[fails].max())
        mean_failure = (w[:, None] * u[fails]).sum(axis=0) / w.sum()
    return make_result("cross_entropy", p, cov, lognormal_interval(p, cov, confidence), evaluations,
                       levels, failure_set(evaluated_u, evaluated_g, d), mean_failure, reached=True,
                       confidence=confidence, d=d, seed=seed, options=options, notes=notes, reliable=reliable)


def _check_options(d, rho, n_per_level, n_final, max_levels, batch_size, confidence,
                   covariance) -> int:
    """Validate the options; return the number of elites ``floor(rho * n_per_level)``."""
    check_common(d, n_per_level, "n_per_level", max_levels, batch_size, confidence)
    if not 0.0 < rho <= MAX_RHO:
        raise ValueError(f"rho must be in (0, {MAX_RHO}], not {rho!r}")
    # A hair of tolerance so 0.1 * 1000 counts as 100 elites despite rounding.
    n_elite = int(math.floor(rho * n_per_level + 1e-9))
    if n_elite < 1:
        raise ValueError(f"rho * n_per_level must be >= 1 (the elites), not {rho * n_per_level:g}")
    if int(n_final) != n_final or n_final < 2:
        raise ValueError(f"n_final must be an integer >= 2 (a CoV needs two samples), not {n_final!r}")
    if covariance not in COVARIANCE_MODES:
        raise ValueError(f"covariance must be one of {COVARIANCE_MODES}, not {covariance!r}")
    return n_elite


def _sample(rng, mean, chol, n):
    """``n`` draws of ``N(mean, chol chol^T)``."""
    return mean + rng.standard_normal((n, mean.size)) @ chol.T


def _log_ratio(u, mean, chol):
    """``log phi(u) - log h(u)``, the log likelihood ratio to the standard normal."""
    z = np.linalg.solve(chol, (u - mean).T).T
    # The (2 pi)^(-d/2) factors cancel.
    return (-0.5 * np.einsum("ij,ij->i", u, u) + 0.5 * np.einsum("ij,ij->i", z, z)
            + np.log(np.diag(chol)).sum())


def effective_samples(log_w, indicator) -> float:
    """Effective sample size ``(sum t)^2 / sum t^2`` of the terms ``t = W 1[indicator]``."""
    if not np.any(indicator):
        return 0.0
    lw = np.asarray(log_w)[np.asarray(indicator, bool)]
    t = np.exp(lw - lw.max())
    return float(t.sum() ** 2 / (t @ t))


def _weight_check(notes: list[str], log_w, indicator) -> tuple[list[str], bool]:
    """Flag an estimate whose weighted terms rest on fewer than MIN_EFFECTIVE_FAILURES samples."""
    ess = effective_samples(log_w, indicator)
    if ess >= MIN_EFFECTIVE_FAILURES:
        return notes, True
    return notes + [f"not reliable: the estimate's weighted terms have an effective sample size of {ess:.1f} "
                    f"(< {MIN_EFFECTIVE_FAILURES:g}), so a few samples carry it; the Gaussian density did not "
                    "settle on the failure region (in high dimension use method = \"subset\")"], False


def _is_estimate(log_w, indicator):
    """Importance-sampling estimate of ``P`` and its CoV from log weights and an indicator."""
    terms = np.where(indicator, np.exp(np.minimum(log_w, 700.0)), 0.0)
    p = float(terms.mean())
    if p <= 0:
        return 0.0, math.inf
    return p, float(terms.std(ddof=1) / (math.sqrt(terms.size) * p))


def shift_z(d: int) -> float:
    """Standard errors a fitted mean must stand from 0 to be kept, in ``d`` dimensions
    (the two-sided normal quantile passing :data:`SHIFT_FALSE_PASSES` of ``d`` noise
    coordinates on average)."""
    return float(stats.norm.isf(0.5 * min(SHIFT_FALSE_PASSES / d, 1.0)))


def _refit(u, log_w, covariance):
    """The weighted CE fit of the Gaussian to the elites.

    Returns:
        ``(mean, chol, ess)``: the new mean, the Cholesky factor of the new
        (diagonal) covariance (the identity for ``"mean"``) and the elites' effective sample
        size ``(sum W)^2 / sum W^2``.
    """
    w = np.exp(log_w - log_w.max())  # scale-free: the fit divides by sum W
    w = w / w.sum()
    ess = float(1.0 / (w @ w))
    mean = w @ u
    d = u.shape[1]
    # Coordinates the elites do not resolve stay at the prior (see the module notes).
    se = np.sqrt((w * w) @ (u - mean) ** 2)
    keep = np.abs(mean) > shift_z(d) * se
    mean = np.where(keep, mean, 0.0)
    if covariance == "mean":
        return mean, np.eye(d), ess
    var = np.where(keep, np.maximum(w @ (u - mean) ** 2, MIN_VARIANCE), 1.0)
    return mean, np.diag(np.sqrt(var)), ess
