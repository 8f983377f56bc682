"""Subset simulation with adaptive conditional sampling.

Subset simulation (Au & Beck 2001, "Estimation of small failure probabilities
in high dimensions by subset simulation", Prob. Eng. Mech. 16:263-277) writes a
small ``P(F)`` as a product of larger conditional probabilities over nested
events ``F_j = {g <= b_j}``, ``b_1 > b_2 > ... > b_m = 0``. Each threshold is the
``p0``-quantile of the current level's samples, so every intermediate level has
conditional probability about ``p0``; the samples below the threshold seed Markov
chains that populate the next level conditional on ``F_j``, and

    ``p_fail = P_1 * ... * P_{m-1} * P_m``  (``= p0^(m-1) P_m`` without ties in g;
    a rejected MCMC step repeats a state, so ties at a threshold do occur, and
    then ``P_j`` is the fraction at or below it, a little above ``p0``).

The chains use the adaptive conditional sampling (aCS) of Papaioannou, Betz,
Zwirglmaier & Straub 2015 ("MCMC algorithms for subset simulation", Prob. Eng.
Mech. 41:89-103): a candidate ``v = rho * u + sigma * z`` with ``z ~ N(0, I)`` and
``rho = sqrt(1 - sigma^2)`` leaves ``N(0, I)`` invariant, so it is accepted exactly
when it stays in ``F_j``, with no density ratio, and it keeps its acceptance rate
in high dimension where component-wise Metropolis grows sticky. ``sigma`` is the
seeds' per-coordinate spread times a scale ``lambda`` tuned toward the acceptance
rate 0.44.

One change from the paper, for the batched ``g``: every chain advances in
lockstep, so each MCMC step is ONE call of ``g`` on all chains, and ``lambda`` is
adapted after each step on that step's acceptance over all chains (the paper
adapts after each group of ``0.1 * N_c`` chains run one after another).
"""

from __future__ import annotations

import math

import numpy as np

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

# Au & Beck 2001 §5 and Papaioannou et al. 2015 §4: p0 = 0.1 balances fewer
# levels against the precision of each conditional estimate.
DEFAULT_P0 = 0.1
# Choice: 1000 samples a level gives a CoV of about 0.3 at p = 1e-6 (Au & Beck fig. 4 scale).
DEFAULT_N_PER_LEVEL = 1000
# Choice: with p0 = 0.1, 20 levels reach p ~ 1e-20, far below any probability of interest.
DEFAULT_MAX_LEVELS = 20
# Papaioannou et al. 2015, Algorithm 5: initial scale and target acceptance rate of aCS.
ACS_INITIAL_SCALE = 0.6
ACS_TARGET_ACCEPTANCE = 0.44
# Papaioannou et al. 2015: p0 above 0.5 would leave fewer chain seeds than chain
# states below the threshold; Au & Beck use p0 <= 0.5 as well.
MAX_P0 = 0.5


def subset_simulation(g: LimitState, d: int, *, p0: float = DEFAULT_P0,
                      n_per_level: int = DEFAULT_N_PER_LEVEL, max_levels: int = DEFAULT_MAX_LEVELS,
                      seed: int | None = 0, batch_size: int | None = None,
                      confidence: float = DEFAULT_CONFIDENCE) -> RareEventResult:
    """Estimate ``P(g(u) < 0)`` for ``u ~ N(0, I_d)`` by subset simulation (aCS chains).

    The estimate is a pure function of ``(g, d, options, seed)``: all randomness
    comes from ``numpy.random.default_rng(seed)`` in a fixed order.

    Coefficient of variation (Au & Beck 2001, eqs. 19-29): level 1 is plain
    Monte Carlo, ``delta_1^2 = (1 - P_1) / (N P_1)``; each later level
    ``delta_j^2 = (1 - P_j) / (N P_j) (1 + gamma_j)`` with the chain correlation
    factor ``gamma_j = 2 sum_k (1 - k / N_s) rho_j(k)`` estimated from the chains'
    indicator autocorrelation (clipped at 0, the conservative side). The total
    ``cov = sqrt(sum_j delta_j^2)`` takes the levels as uncorrelated (Au & Beck's
    working value; their bound for fully correlated levels, ``sum_j delta_j``, is
    ``levels[-1].info['cov_upper']``). The interval is
    lognormal with that CoV (:func:`~asal_batch.rare_event.result.lognormal_interval`).
    Ignoring the correlation between levels understates the spread: on the linear
    limit state of the tests (d = 20, p = 1e-6, default options, 200 seeds) the
    stated CoV averaged 0.35, the observed spread of the estimates 0.44, and the
    95 % interval covered p in 86 % of the seeds.

    Edge cases: if the first (plain Monte Carlo) level already has at least
    ``p0 * n_per_level`` failures, the plain Monte Carlo estimate is returned with
    its Clopper-Pearson interval. If ``max_levels`` levels are used without
    reaching ``g < 0``, the result has ``reached=False``: ``p_fail`` estimates
    ``P(g <= b)`` at the last threshold ``b > 0``, an upper bound, with
    ``ci_low = 0``.

    Args:
        g: Batched limit state, ``(N, d) -> (N,)``, failure where negative.
        d: Latent dimension.
        p0: Conditional probability of each intermediate level, in (0, 0.5].
        n_per_level: Samples per level; ``n_per_level * p0`` must be an integer
            (the number of chains).
        max_levels: Most sampling levels, the first (plain Monte Carlo) included.
        seed: Seed of the numpy Generator.
        batch_size: Largest rows per call of ``g`` (None: one call a step).
        confidence: Two-sided level of the interval.

    Returns:
        A :class:`~asal_batch.rare_event.RareEventResult` with ``method="subset"``;
        each level records its threshold, every sample's g, its evaluations, its
        conditional probability and, in ``info``, the acceptance rate, the aCS
        scale, ``gamma`` and ``delta``.

    Raises:
        ValueError: On invalid options or a malformed ``g``.
    """
    n_chains = _check_options(d, p0, n_per_level, max_levels, batch_size, confidence)
    n, d = int(n_per_level), int(d)
    options = {"p0": p0, "n_per_level": n, "max_levels": int(max_levels), "batch_size": batch_size}
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, d))  # the same first draw as monte_carlo(g, d, n, seed)
    gv = evaluate(g, u, batch_size)
    if int((gv < 0).sum()) >= n_chains:
        note = f"the first level had >= p0 * n_per_level = {n_chains} failures: plain Monte Carlo"
        return monte_carlo_result("subset", u, gv, confidence=confidence, seed=seed,
                                  options=options, notes=[note])

    evaluated_u, evaluated_g = [u], [gv]
    evaluations, levels, notes = n, [], []
    # Chain layout of the current level: (n_chains, L) g values and each chain's
    # length; the first level is independent samples, so it has no chains.
    chain_g, lengths = None, None
    log_p, deltas, scale, reached = 0.0, [], ACS_INITIAL_SCALE, True
    level_evals, level_info = n, {}
    for level in range(int(max_levels)):
        order = np.argsort(gv, kind="stable")
        n_fail = int((gv < 0).sum())
        # Threshold: the n_chains-th smallest g, so F_j = {g <= b} holds at least
        # n_chains samples (exactly n_chains without ties: P_j = p0).
        b = float(gv[order[n_chains - 1]])
        final = n_fail >= n_chains or b <= 0.0
        if final:
            # b <= 0 with fewer failures than chains means ties at g = 0: the
            # failure event {g < 0} is the next level either way, so stop here.
            b = 0.0
        inside = gv < 0 if final else gv <= b
        p_level = float(inside.mean())
        gamma = _chain_correlation(chain_g, lengths, b, final, p_level)
        delta = math.sqrt((1 - p_level) / (n * p_level) * (1 + gamma)) if p_level > 0 else math.inf
        deltas.append(delta)
        log_p += math.log(p_level) if p_level > 0 else -math.inf
        levels.append(LevelRecord(threshold=b, g=gv, evaluations=level_evals, probability=p_level,
                                  info={**level_info, "gamma": gamma, "delta": delta,
                                        "cov_upper": float(sum(deltas))}))
        if final:
            break
        if level == int(max_levels) - 1:
            reached = False
            notes.append(f"max_levels = {max_levels} reached at threshold b = {b:.4g} > 0: "
                         "p_fail is an estimate of P(g <= b), an upper bound of the failure probability")
            break
        seeds = order[:n_chains]
        u, gv, chain_g, lengths, scale, level_evals, level_info, new = _acs_level(
            g, u[seeds], gv[seeds], b, n, scale, rng, batch_size)
        evaluated_u.append(new[0])
        evaluated_g.append(new[1])
        evaluations += level_evals

    p = math.exp(log_p)
    cov = math.sqrt(sum(x * x for x in deltas))
    low, high = lognormal_interval(p, cov, confidence)
    if not reached:
        low = 0.0
    fails = gv < 0  # the last level's failing samples are draws from N(0, I) given failure
    mean_failure = u[fails].mean(axis=0) if reached and fails.any() else None
    return make_result("subset", p, cov, (low, high), evaluations, levels,
                       failure_set(evaluated_u, evaluated_g, d), mean_failure, reached=reached,
                       confidence=confidence, d=d, seed=seed, options=options, notes=notes)


def _check_options(d, p0, n_per_level, max_levels, batch_size, confidence) -> int:
    """Validate the options; return the number of chains ``n_per_level * p0``."""
    check_common(d, n_per_level, "n_per_level", max_levels, batch_size, confidence)
    if not 0.0 < p0 <= MAX_P0:
        raise ValueError(f"p0 must be in (0, {MAX_P0}], not {p0!r}")
    n_chains = n_per_level * p0
    if abs(n_chains - round(n_chains)) > 1e-9 or round(n_chains) < 1:
        raise ValueError(f"n_per_level * p0 must be an integer >= 1 (the number of chains), "
                         f"not {n_per_level} * {p0} = {n_chains:g}")
    return int(round(n_chains))


def _acs_level(g, seeds_u, seeds_g, b, n, scale, rng, batch_size):
    """Grow ``n`` samples of ``F = {g <= b}`` from the seeds by aCS chains in lockstep.

    Each seed is the first state of its chain (it already lies in F and costs
    nothing); chain lengths are ``n / n_chains``, the first ``n % n_chains`` one longer.

    Returns:
        ``(u, g, chain_g, lengths, scale, evaluations, info, (new_u, new_g))``: the
        level's ``n`` samples chain by chain, the chains' g values ``(n_chains, L)``
        for the correlation factor, the adapted scale, the evaluations spent, the
        diagnostics, and every evaluated candidate (for the failure set).
    """
    n_chains, d = seeds_u.shape
    lengths = np.full(n_chains, n // n_chains)
    lengths[: n % n_chains] += 1
    length = int(lengths.max())
    # The seeds' per-coordinate spread sets the proposal shape (Papaioannou et al.
    # 2015, Alg. 5); with a single seed there is no spread, so use the prior's 1.
    spread = seeds_u.std(axis=0, ddof=1) if n_chains > 1 else np.ones(d)
    chain_u = np.empty((n_chains, length, d))
    chain_g = np.full((n_chains, length), np.nan)
    chain_u[:, 0], chain_g[:, 0] = seeds_u, seeds_g
    cur_u, cur_g = seeds_u.copy(), seeds_g.copy()
    cand_u, cand_g, accepted, proposed, scales = [], [], 0, 0, []
    for step in range(1, length):
        active = np.flatnonzero(lengths > step)
        sigma = np.minimum(scale * spread, 1.0)
        rho = np.sqrt(1.0 - sigma ** 2)
        v = rho * cur_u[active] + sigma * rng.standard_normal((active.size, d))
        gv = evaluate(g, v, batch_size)  # one batched call for all chains
        ok = gv <= b
        cur_u[active[ok]], cur_g[active[ok]] = v[ok], gv[ok]
        chain_u[active, step], chain_g[active, step] = cur_u[active], cur_g[active]
        cand_u.append(v)
        cand_g.append(gv)
        accepted += int(ok.sum())
        proposed += active.size
        scales.append(scale)
        # Robbins-Monro step on log(scale) toward the target acceptance rate.
        scale = math.exp(math.log(scale) + (ok.mean() - ACS_TARGET_ACCEPTANCE) / math.sqrt(step))
    mask = np.arange(length)[None, :] < lengths[:, None]
    info = {"acceptance": accepted / proposed if proposed else math.nan,
            "scale_mean": float(np.mean(scales)) if scales else scale, "chains": n_chains}
    new = (np.concatenate(cand_u) if cand_u else np.empty((0, d)),
           np.concatenate(cand_g) if cand_g else np.empty(0))
    return chain_u[mask], chain_g[mask], chain_g, lengths, scale, proposed, info, new


def _chain_correlation(chain_g, lengths, b, final, p_level) -> float:
    """Au & Beck's chain correlation factor ``gamma_j`` of a level's indicator.

    ``gamma = 2 sum_{k=1}^{N_s-1} (1 - k / N_s) R(k) / R(0)``, with ``R(k)`` the
    indicator's autocovariance at lag ``k`` averaged over every pair of states
    ``k`` apart in one chain and ``R(0) = P (1 - P)``; ``N_s`` the mean chain length.
    Zero for the independent first level and for a level all in or all out of
    the next event (no variance).
    """
    if chain_g is None or not 0.0 < p_level < 1.0:
        return 0.0
    filled = np.nan_to_num(chain_g, nan=np.inf)  # padding past a chain's end is never inside
    ind = (filled < 0) if final else (filled <= b)
    length, n_s = ind.shape[1], float(lengths.mean())
    r0 = p_level * (1 - p_level)
    gamma = 0.0
    for k in range(1, length):
        pairs = np.arange(length - k)[None, :] < (lengths - k)[:, None]
        n_pairs = int(pairs.sum())
        if n_pairs == 0:
            break
        r_k = float((ind[:, :-k] & ind[:, k:])[pairs].sum()) / n_pairs - p_level ** 2
        gamma += 2.0 * (1.0 - k / n_s) * r_k / r0
    return max(gamma, 0.0)
