"""The result every rare-event estimator returns, and the helpers they share.

All estimators work in a latent standard normal space: ``u ~ N(0, I_d)`` and a
limit-state function ``g(u)`` that fails where ``g(u) < 0``. ``g`` is *batched*:
it maps an ``(N, d)`` array to ``(N,)`` values, because in use one call is one
compiled batch of simulator episodes. :func:`evaluate` is the one place that
calls it, so batch splitting, the shape check and the NaN check live here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy import stats

LimitState = Callable[[np.ndarray], np.ndarray]

# Choice: 95 % two-sided intervals, as everywhere else in the study reports.
DEFAULT_CONFIDENCE = 0.95


@dataclass
class LevelRecord:
    """One sampling level of an estimator.

    Attributes:
        threshold: The level's threshold ``b``: the next intermediate failure
            event is ``g <= b``; ``0.0`` on the final level (the failure event itself).
        g: Limit-state values of all samples of the level (for a figure of the
            levels' distributions); MCMC repeats of a rejected state are included,
            since they are samples of the level.
        evaluations: Calls of ``g`` spent on this level (one per new sample).
        probability: The level's probability estimate: for subset simulation the
            conditional ``P(g <= b | previous level)``, for cross-entropy the
            importance-sampling estimate of ``P(g <= b)``.
        info: Method-specific diagnostics (acceptance rate, chain correlation
            factor, proposal scale, sampling-density mean, ...).
    """

    threshold: float
    g: np.ndarray
    evaluations: int
    probability: float
    info: dict = field(default_factory=dict)


class Driver(NamedTuple):
    """One latent coordinate of a failure point.

    Attributes:
        index: Position in the latent vector.
        name: Its name from the layout, or ``"u[index]"``.
        value: The coordinate (standard deviations of that latent input).
        importance: ``value**2 / |u|**2``, the share of the squared distance
            from the origin, as FORM's importance factors ``alpha_i**2``.
    """

    index: int
    name: str
    value: float
    importance: float


@dataclass
class RareEventResult:
    """A failure-probability estimate, alike for every method.

    Attributes:
        p_fail: The estimate of ``P(g(u) < 0)``; where ``reached`` is False, an
            estimate of an upper bound (the probability of the last level reached).
        ci_low, ci_high: The confidence interval (see each method for how).
        cov: Coefficient of variation of the estimator (``inf`` with no failures).
        evaluations: Calls of ``g`` in total (rows passed to it).
        method: ``"subset"``, ``"cross_entropy"`` or ``"monte_carlo"``.
        levels: Per-level records, in sampling order.
        failures_u: Every evaluated failing latent vector, ``(k, d)``, nearest
            the origin first (so row 0 is the most likely failure).
        failures_g: Their limit-state values, ``(k,)``.
        most_likely_failure: The failing vector of highest standard-normal
            density (smallest norm) among those evaluated, or None without any.
            In high dimension it is only a rough design point: the coordinates
            that do not matter still scatter about +-1 (see ``mean_failure``).
        mean_failure: An estimate of the mean of ``u`` given failure (the final
            level's failing samples, importance-weighted where the method
            weights), or None. It is less noisy than ``most_likely_failure`` in
            the coordinates that do not matter.
        reached: False where ``max_levels`` ran out before the failure event was
            reached; then ``p_fail`` and ``ci_high`` bound the probability from above
            and ``ci_low`` is 0.
        confidence: The interval's two-sided confidence level.
        d: Latent dimension.
        seed: The seed the estimate was drawn with.
        options: The options it ran with.
        notes: Plain-language remarks (a shortcut taken, a bound returned).
        reliable: False where the method itself says the estimate cannot be
            trusted (importance weights that rest on a few samples); ``notes``
            says why.
    """

    p_fail: float
    ci_low: float
    ci_high: float
    cov: float
    evaluations: int
    method: str
    levels: list[LevelRecord]
    failures_u: np.ndarray
    failures_g: np.ndarray
    most_likely_failure: np.ndarray | None
    mean_failure: np.ndarray | None = None
    reached: bool = True
    confidence: float = DEFAULT_CONFIDENCE
    d: int = 0
    seed: int | None = None
    options: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    reliable: bool = True

    @property
    def beta(self) -> float:
        """The generalized reliability index ``-Phi^-1(p_fail)`` (inf at p_fail = 0)."""
        return float(stats.norm.isf(self.p_fail)) if self.p_fail > 0 else math.inf

    def drivers(self, names: Sequence[str] | None = None, top: int | None = None,
                of: str = "most_likely") -> list[Driver]:
        """The coordinates of a failure point, those that move it most first.

        Args:
            names: One name per latent coordinate (the layout of ``u``); default
                ``u[i]``.
            top: Keep only the first ``top``.
            of: ``"most_likely"`` (the smallest-norm failure) or ``"mean"``
                (``mean_failure``).

        Returns:
            :class:`Driver` tuples ranked by ``|value|``, largest first; empty when
            no failure was found.

        Raises:
            ValueError: On a wrong number of names or an unknown ``of``.
        """
        if of not in ("most_likely", "mean"):
            raise ValueError(f"of must be 'most_likely' or 'mean', not {of!r}")
        point = self.most_likely_failure if of == "most_likely" else self.mean_failure
        if point is None:
            return []
        point = np.asarray(point, float)
        if names is None:
            names = [f"u[{i}]" for i in range(point.size)]
        elif len(names) != point.size:
            raise ValueError(f"names has {len(names)} entries for a latent vector of {point.size}")
        norm2 = float(point @ point)
        # Stable sort so equal magnitudes keep layout order: reproducible tables.
        order = np.argsort(-np.abs(point), kind="stable")[:top]
        return [Driver(int(i), str(names[i]), float(point[i]),
                       float(point[i] ** 2 / norm2) if norm2 > 0 else 0.0) for i in order]

    def summary(self) -> str:
        """A one-line description: estimate, interval, CoV, evaluations, levels."""
        bound = "" if self.reached else " (upper bound: failure level not reached)"
        return (f"{self.method}: p_fail = {self.p_fail:.3g} [{self.ci_low:.3g}, {self.ci_high:.3g}] "
                f"({self.confidence:.0%}), CoV {self.cov:.2f}, {self.evaluations} evaluations, "
                f"{len(self.levels)} levels{bound}")


def evaluate(g: LimitState, u: np.ndarray, batch_size: int | None = None) -> np.ndarray:
    """``g`` on the rows of ``u``, in calls of at most ``batch_size`` rows.

    Args:
        g: The batched limit state.
        u: ``(N, d)`` latent vectors.
        batch_size: Largest rows per call; None for one call.

    Returns:
        ``(N,)`` float64 limit-state values.

    Raises:
        ValueError: If ``g`` returns the wrong shape or NaN (a NaN is neither a
            success nor a failure, so no estimate could count it honestly).
    """
    n = u.shape[0]
    step = n if not batch_size else int(batch_size)
    parts = []
    for start in range(0, n, max(step, 1)):
        chunk = u[start:start + step]
        out = np.asarray(g(chunk), dtype=np.float64).reshape(-1)
        if out.shape != (chunk.shape[0],):
            raise ValueError(f"g returned {out.size} values for a batch of {chunk.shape[0]} rows; "
                             "it must map an (N, d) array to (N,) values")
        parts.append(out)
    values = np.concatenate(parts) if parts else np.empty(0)
    if np.isnan(values).any():
        raise ValueError(f"g returned NaN for {int(np.isnan(values).sum())} of {n} samples")
    return values


def check_common(d: int, n: int, n_name: str, max_levels: int | None, batch_size: int | None,
                 confidence: float) -> None:
    """Raise a ValueError naming the first invalid option shared by the estimators."""
    if int(d) != d or d < 1:
        raise ValueError(f"d must be a positive integer, not {d!r}")
    if int(n) != n or n < 1:
        raise ValueError(f"{n_name} must be a positive integer, not {n!r}")
    if max_levels is not None and (int(max_levels) != max_levels or max_levels < 1):
        raise ValueError(f"max_levels must be a positive integer, not {max_levels!r}")
    if batch_size is not None and (int(batch_size) != batch_size or batch_size < 1):
        raise ValueError(f"batch_size must be a positive integer or None, not {batch_size!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), not {confidence!r}")


def lognormal_interval(p: float, cov: float, confidence: float) -> tuple[float, float]:
    """A confidence interval for an estimate with a given coefficient of variation.

    The estimator is taken as lognormal with median ``p`` and coefficient of
    variation ``cov``, so ``ln p`` has standard deviation ``s = sqrt(ln(1 + cov^2))``
    and the interval is ``p * exp(-+ z s)``. Why lognormal: the estimators of
    small probabilities are products (subset simulation) or means of skewed
    weights (importance sampling), their spread is right-skewed, and a normal
    interval would dip below zero at a CoV above ~0.5.

    Args:
        p: The estimate.
        cov: Its coefficient of variation.
        confidence: Two-sided level.

    Returns:
        ``(low, high)``; ``(0, 1)`` when ``p`` is 0 or the CoV is not finite.
    """
    if p <= 0 or not math.isfinite(cov):
        return 0.0, 1.0
    z = float(stats.norm.isf((1 - confidence) / 2))
    s = math.sqrt(math.log1p(cov * cov))
    return p * math.exp(-z * s), min(p * math.exp(z * s), 1.0)


def clopper_pearson(k: int, n: int, confidence: float) -> tuple[float, float]:
    """The exact (Clopper-Pearson) binomial interval of ``k`` failures in ``n`` trials.

    Chosen over Wilson for plain Monte Carlo because at the few failures of a
    rare event it never under-covers, and it is exact at ``k = 0``.
    """
    alpha = 1 - confidence
    low = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return low, high


def failure_set(us: list[np.ndarray], gs: list[np.ndarray], d: int) -> tuple[np.ndarray, np.ndarray]:
    """The failing rows of every evaluated batch, nearest the origin first.

    Args:
        us: Evaluated latent batches (each row evaluated once, so no duplicates).
        gs: Their limit-state values.
        d: Latent dimension (for the empty ``(0, d)`` result).

    Returns:
        ``(failures_u, failures_g)``.
    """
    fu = [u[g < 0] for u, g in zip(us, gs)]
    fg = [g[g < 0] for g in gs]
    failures_u = np.concatenate(fu) if fu else np.empty((0, d))
    failures_g = np.concatenate(fg) if fg else np.empty(0)
    order = np.argsort(np.einsum("ij,ij->i", failures_u, failures_u), kind="stable")
    return failures_u[order], failures_g[order]


def make_result(method: str, p: float, cov: float, interval: tuple[float, float], evaluations: int,
                levels: list[LevelRecord], failures: tuple[np.ndarray, np.ndarray],
                mean_failure: np.ndarray | None, *, reached: bool, confidence: float, d: int,
                seed, options: dict, notes: list[str], reliable: bool = True) -> RareEventResult:
    """Assemble a :class:`RareEventResult` (the most likely failure is row 0 of the failures)."""
    failures_u, failures_g = failures
    return RareEventResult(
        p_fail=float(p), ci_low=float(interval[0]), ci_high=float(interval[1]), cov=float(cov),
        evaluations=int(evaluations), method=method, levels=levels,
        failures_u=failures_u, failures_g=failures_g,
        most_likely_failure=failures_u[0].copy() if len(failures_u) else None,
        mean_failure=mean_failure, reached=reached, confidence=confidence, d=int(d),
        seed=seed, options=dict(options), notes=list(notes), reliable=bool(reliable))
