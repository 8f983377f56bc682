"""Rare-event estimators of a failure probability over latent standard normal inputs.

A study's random inputs are written as a latent vector ``u ~ N(0, I_d)`` and an
outcome as a limit state ``g(u)``: success where ``g >= 0``, failure where
``g < 0``. ``g`` is batched (``(N, d) -> (N,)``), one call a batch of episodes,
and every estimator calls it a whole level (or a whole MCMC step of all chains)
at a time.

* :func:`subset_simulation`: Au & Beck 2001 with adaptive conditional sampling
  (Papaioannou et al. 2015), chains in lockstep; robust to several failure regions.
* :func:`cross_entropy`: cross-entropy adaptive importance sampling with a
  Gaussian density (mean shift by default); cheapest near one design point.
* :func:`monte_carlo`: plain Monte Carlo with the exact binomial interval, the
  reference; :func:`brute_force_episodes` says what it would cost for a given CoV.
* :func:`run_lockstep`: several estimates at once, each round of their ``g`` calls
  merged into one batch (one install's Markov step is a few dozen episodes).

All return a :class:`RareEventResult` (estimate, interval, CoV, evaluations,
per-level records, the failures found and the most likely one, whose
:meth:`RareEventResult.drivers` rank the latent coordinates that move it most).
The package depends on numpy and scipy only, never JAX: ``g`` may be a jitted
batch of simulator episodes, but the estimators do not care.
"""

from asal_batch.rare_event.cross_entropy import cross_entropy
from asal_batch.rare_event.lockstep import LockstepAborted, run_lockstep
from asal_batch.rare_event.monte_carlo import brute_force_episodes, monte_carlo
from asal_batch.rare_event.result import Driver, LevelRecord, RareEventResult
from asal_batch.rare_event.subset import subset_simulation

__all__ = ["Driver", "LevelRecord", "LockstepAborted", "RareEventResult", "brute_force_episodes",
           "cross_entropy", "monte_carlo", "run_lockstep", "subset_simulation"]
