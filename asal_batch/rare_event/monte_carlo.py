"""Plain Monte Carlo, the reference the rare-event methods are measured against."""

from __future__ import annotations

import math

import numpy as np

from asal_batch.rare_event.result import (
    DEFAULT_CONFIDENCE,
    LevelRecord,
    LimitState,
    RareEventResult,
    check_common,
    clopper_pearson,
    evaluate,
    failure_set,
    make_result,
)


def monte_carlo(g: LimitState, d: int, n: int, seed: int | None = 0, batch_size: int | None = None,
                confidence: float = DEFAULT_CONFIDENCE) -> RareEventResult:
    """Plain Monte Carlo estimate of ``P(g(u) < 0)`` for ``u ~ N(0, I_d)``.

    The samples are ``numpy.random.default_rng(seed).standard_normal((n, d))``, the
    same first draw as the first level of :func:`~asal_batch.rare_event.subset_simulation`
    and :func:`~asal_batch.rare_event.cross_entropy`, so at a common seed and
    sample count the three see the same first level.

    Args:
        g: Batched limit state, ``(N, d) -> (N,)``, failure where negative.
        d: Latent dimension.
        n: Samples.
        seed: Seed of the numpy Generator.
        batch_size: Largest rows per call of ``g`` (None: one call).
        confidence: Two-sided level of the Clopper-Pearson interval.

    Returns:
        The estimate ``k / n`` with its exact binomial interval and the CoV
        ``sqrt((1 - p) / (n p))`` (inf without failures).

    Raises:
        ValueError: On invalid options or a malformed ``g``.
    """
    check_common(d, n, "n", None, batch_size, confidence)
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((int(n), int(d)))
    gv = evaluate(g, u, batch_size)
    options = {"n": int(n), "batch_size": batch_size}
    return monte_carlo_result("monte_carlo", u, gv, confidence=confidence, seed=seed,
                              options=options, notes=[])


def monte_carlo_result(method: str, u: np.ndarray, gv: np.ndarray, *, confidence: float, seed,
                       options: dict, notes: list[str]) -> RareEventResult:
    """The plain Monte Carlo result of one evaluated batch (shared with the shortcuts
    the other methods take when failures are common)."""
    n, d = u.shape
    fails = gv < 0
    k = int(fails.sum())
    p = k / n
    cov = math.sqrt((1 - p) / (n * p)) if k else math.inf
    level = LevelRecord(threshold=0.0, g=gv, evaluations=n, probability=p,
                        info={"failures": k})
    mean_failure = u[fails].mean(axis=0) if k else None
    return make_result(method, p, cov, clopper_pearson(k, n, confidence), n, [level],
                       failure_set([u], [gv], d), mean_failure, reached=True,
                       confidence=confidence, d=d, seed=seed, options=options, notes=notes)


def brute_force_episodes(p: float, cov: float) -> int:
    """Plain Monte Carlo samples needed for a given coefficient of variation.

    The binomial estimator of ``p`` from ``n`` samples has CoV
    ``sqrt((1 - p) / (n p))``, so ``n = (1 - p) / (p cov^2)``: what a rare-event
    estimate with this ``cov`` would have cost by brute force.

    Args:
        p: Failure probability, in (0, 1).
        cov: Target coefficient of variation, > 0.

    Returns:
        The sample count, rounded up.

    Raises:
        ValueError: If ``p`` or ``cov`` is out of range.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), not {p!r}")
    if not (cov > 0 and math.isfinite(cov)):
        raise ValueError(f"cov must be positive and finite, not {cov!r}")
    return int(math.ceil((1 - p) / (p * cov * cov)))
