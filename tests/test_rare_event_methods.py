"""Rare-event estimators against failure probabilities known exactly (numpy only, no JAX).

Every estimate here is seeded, so each test is deterministic; the docstrings
give the seed, the tolerance, and how often the tolerance held over many seeds
when it was chosen, so a pass is not a lucky seed.
"""

import importlib
import math

import numpy as np
import pytest
from scipy import integrate, stats

from asal_batch.rare_event import (
    RareEventResult,
    brute_force_episodes,
    cross_entropy,
    monte_carlo,
    run_lockstep,
    subset_simulation,
)

D = 20
P_RARE = 1e-6
BETA = float(stats.norm.isf(P_RARE))  # 4.753424...
# Unit normal of the linear limit state: three coordinates matter, in this order.
A = np.array([0.8, -0.5, 0.3] + [0.1] * 17)
A = A / np.linalg.norm(A)
MAX_EVALUATIONS = 20_000
FACTOR = 1.5


def linear(beta, a=A):
    """``g = beta - a.u``: ``P(g < 0) = Phi(-beta)`` exactly for a unit ``a``."""
    return lambda u: beta - u @ a


# Parabolic limit state in d = 10: g = b - u_1 - k u_2^2, so
# P(F) = E[Phi(k u_2^2 - b)], a one-dimensional integral; b = 3.885 gives ~1e-4.
D_PARABOLA, K_PARABOLA, B_PARABOLA = 10, 0.1, 3.885
P_PARABOLA = integrate.quad(lambda x: stats.norm.cdf(K_PARABOLA * x * x - B_PARABOLA) * stats.norm.pdf(x),
                            -np.inf, np.inf, epsabs=0, epsrel=1e-10)[0]


def parabola(u):
    return B_PARABOLA - u[:, 0] - K_PARABOLA * u[:, 1] ** 2


class Counting:
    """Wraps a limit state, recording the size of every call."""

    def __init__(self, g):
        self.g, self.sizes = g, []

    def __call__(self, u):
        self.sizes.append(len(u))
        return self.g(u)


@pytest.fixture(scope="module")
def rare_runs():
    """The 1e-6 linear case, seed 0: subset simulation at 3000 samples a level and
    cross-entropy at its defaults."""
    g = linear(BETA)
    return {"subset": subset_simulation(g, D, n_per_level=3000, seed=0),
            "cross_entropy": cross_entropy(g, D, seed=0)}


@pytest.mark.parametrize("method", ["subset", "cross_entropy"])
def test_linear_1e6_within_factor_1_5_under_20000_evaluations(rare_runs, method):
    """d = 20, p = Phi(-beta) = 1e-6 exactly, seed 0: the estimate lies within a factor
    1.5 of p (0.667e-6 .. 1.5e-6), with at most 20,000 calls of g, and its 95 %
    interval covers p. Over 200 seeds the factor held in 91.5 % (subset, n_per_level
    3000, 16,500-19,200 evaluations) and 99.5 % (cross-entropy, 4,000-5,000)."""
    r = rare_runs[method]
    print(f"\n{r.summary()}")
    assert r.method == method and r.reached
    assert P_RARE / FACTOR < r.p_fail < P_RARE * FACTOR
    assert r.evaluations <= MAX_EVALUATIONS
    assert r.evaluations == sum(level.evaluations for level in r.levels)
    assert r.ci_low <= P_RARE <= r.ci_high
    assert 0 < r.cov < 0.5
    assert r.beta == pytest.approx(BETA, abs=0.2)


def test_intervals_cover_the_true_probability_over_seeds():
    """p = 1e-6, default options, seeds 0-19: the 95 % interval covers p in at least
    14 of 20 (subset) and 17 of 20 (cross-entropy) seeds; the mean estimate is within
    25 % (subset) and 10 % (cross-entropy) of p, which catches a bias. Measured over
    200 seeds: coverage 86 % and 93.5 %; the subset CoV formula ignores the
    correlation between levels and understates the spread (0.35 against 0.44)."""
    g = linear(BETA)
    for method, run, min_cover, bias in [(subset_simulation, "subset", 14, 0.25),
                                         (cross_entropy, "cross_entropy", 17, 0.10)]:
        results = [method(g, D, seed=s) for s in range(20)]
        covered = sum(r.ci_low <= P_RARE <= r.ci_high for r in results)
        mean = np.mean([r.p_fail for r in results])
        assert covered >= min_cover, (run, covered)
        assert abs(mean / P_RARE - 1) < bias, (run, mean)


def test_common_failures_agree_with_the_exact_value():
    """p = 0.05 (linear, d = 20), seed 3: subset simulation (two levels), cross-entropy
    (mean shift and diagonal) and plain Monte Carlo (2000 samples, Clopper-Pearson)
    all cover p with their 95 % intervals."""
    p = 0.05
    g = linear(float(stats.norm.isf(p)))
    results = [subset_simulation(g, D, seed=3), cross_entropy(g, D, seed=3),
               cross_entropy(g, D, seed=3, covariance="diagonal"), monte_carlo(g, D, 2000, seed=3)]
    for r in results:
        assert r.reached
        assert r.ci_low <= p <= r.ci_high, r.summary()
    assert len(results[0].levels) == 2
    assert results[3].evaluations == 2000 and results[3].method == "monte_carlo"


@pytest.mark.parametrize("method", [subset_simulation, cross_entropy])
def test_frequent_failures_return_plain_monte_carlo(method):
    """p = 0.3 > p0 = rho = 0.1, seed 5: the first level already has enough failures,
    so the result is exactly monte_carlo(g, d, 1000, seed 5), with a note."""
    g = linear(float(stats.norm.isf(0.3)))
    r, mc = method(g, D, seed=5), monte_carlo(g, D, 1000, seed=5)
    assert (r.p_fail, r.ci_low, r.ci_high, r.evaluations) == (mc.p_fail, mc.ci_low, mc.ci_high, 1000)
    assert len(r.levels) == 1 and "plain Monte Carlo" in r.notes[0]
    assert mc.ci_low <= 0.3 <= mc.ci_high


@pytest.mark.parametrize("method, kwargs", [(subset_simulation, {"n_per_level": 2000}),
                                            (cross_entropy, {})])
def test_parabolic_limit_state(method, kwargs):
    """Parabolic g = 3.885 - u_1 - 0.1 u_2^2 in d = 10, p = 1.0e-4 by quadrature, seed 0:
    the estimate is within a factor 1.5 and the 95 % interval covers p. Over 100
    seeds: factor held in 87 % (subset, n_per_level 2000) and 95 % (cross-entropy)."""
    assert P_PARABOLA == pytest.approx(1e-4, rel=0.01)
    r = method(parabola, D_PARABOLA, seed=0, **kwargs)
    assert P_PARABOLA / FACTOR < r.p_fail < P_PARABOLA * FACTOR
    assert r.ci_low <= P_PARABOLA <= r.ci_high


def test_series_system_subset_finds_both_regions_and_cross_entropy_says_it_stalled():
    """g = b - |u_1| in d = 10, p = 2 Phi(-b) = 1e-4, seed 0: subset simulation
    (n_per_level 2000) is within a factor 1.5 and finds failures on both sides (100
    of 100 seeds; factor held in 92); the single-Gaussian cross-entropy stalls
    between the two regions and flags its result as an upper bound."""
    b = float(stats.norm.isf(0.5e-4))

    def g(u):
        return b - np.abs(u[:, 0])

    r = subset_simulation(g, 10, n_per_level=2000, seed=0)
    assert 1e-4 / FACTOR < r.p_fail < 1e-4 * FACTOR
    assert (r.failures_u[:, 0] > 0).any() and (r.failures_u[:, 0] < 0).any()
    ce = cross_entropy(g, 10, seed=0)
    assert not ce.reached and ce.ci_low == 0 and ce.p_fail >= 1e-4
    assert "stalled" in ce.notes[0] and ce.evaluations < 20 * 1000


@pytest.mark.parametrize("method, max_levels", [(subset_simulation, 3), (cross_entropy, 2)])
def test_max_levels_gives_a_flagged_upper_bound(method, max_levels):
    """p = 1e-6 with too few levels, seed 0: reached is False, p_fail (an estimate of
    the last level's probability) is above p, the interval starts at 0."""
    r = method(linear(BETA), D, max_levels=max_levels, seed=0)
    assert not r.reached and r.ci_low == 0.0
    assert P_RARE < r.p_fail <= r.ci_high
    assert len(r.levels) == max_levels and "upper bound" in r.notes[0]
    assert "upper bound" in r.summary()


@pytest.mark.parametrize("method", ["subset", "cross_entropy"])
def test_most_likely_failure_lies_near_the_design_point(rare_runs, method):
    """The design point of the linear case is beta * a. The smallest-norm failure
    among the evaluated samples is a rough estimate in d = 20, since the 17
    coordinates that do not matter still scatter: over 200 seeds its distance to
    beta * a stayed below 3.01 and its cosine to a above 0.84, its largest
    coordinate was u[0] in 96.5 % and among the top two in all; the conditional
    mean of the failures was within 0.92 and ranked u[0], u[1], u[2] in all.
    Asserted for seed 0 with a margin."""
    r: RareEventResult = rare_runs[method]
    x = r.most_likely_failure
    assert x is not None and linear(BETA)(x[None])[0] < 0
    assert np.array_equal(x, r.failures_u[0])
    assert np.all(np.diff(np.linalg.norm(r.failures_u, axis=1)) >= 0)
    assert np.all(r.failures_g < 0) and len(r.failures_g) == len(r.failures_u)
    assert np.linalg.norm(x - BETA * A) < 3.3
    assert x @ A / np.linalg.norm(x) > 0.8
    assert BETA <= np.linalg.norm(x) < BETA + 1.2
    top = r.drivers(top=2)
    assert 0 in {d.index for d in top}
    assert np.sign(x[0]) == 1 and np.sign(x[1]) == -1
    assert np.linalg.norm(r.mean_failure - BETA * A) < 1.0
    names = [f"input{i}" for i in range(D)]
    ranked = r.drivers(names, of="mean")
    assert [d.name for d in ranked[:3]] == ["input0", "input1", "input2"]
    assert sum(d.importance for d in ranked) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="names"):
        r.drivers(names[:3])


def test_calls_are_batched_and_batch_size_changes_nothing():
    """Subset simulation makes one call for the first level and one per lockstep MCMC
    step (100 chains of 10 states: 9 steps a level); cross-entropy one call a level.
    With batch_size = 64 no call exceeds 64 rows and the result is identical."""
    g = Counting(linear(BETA))
    r = subset_simulation(g, D, seed=1)
    assert g.sizes[0] == 1000 and set(g.sizes[1:]) == {100}
    assert len(g.sizes) == 1 + 9 * (len(r.levels) - 1)
    assert sum(g.sizes) == r.evaluations
    split = Counting(linear(BETA))
    r64 = subset_simulation(split, D, seed=1, batch_size=64)
    assert max(split.sizes) == 64 and r64.p_fail == r.p_fail and r64.evaluations == r.evaluations
    g = Counting(linear(BETA))
    r = cross_entropy(g, D, seed=1)
    assert g.sizes == [level.evaluations for level in r.levels]
    assert cross_entropy(linear(BETA), D, seed=1, batch_size=64).p_fail == r.p_fail


def test_uneven_chain_lengths():
    """p0 = 0.3 with 1000 samples: 300 chains, 100 of 4 states and 200 of 3; the
    level still holds 1000 samples, and p = 1e-4 (linear, d = 20, seed 2) is
    estimated within a factor 2."""
    r = subset_simulation(linear(float(stats.norm.isf(1e-4))), D, p0=0.3, seed=2)
    assert all(level.g.size == 1000 for level in r.levels)
    assert r.evaluations == 1000 + 700 * (len(r.levels) - 1)
    assert 0.5e-4 < r.p_fail < 2e-4


def test_estimates_are_deterministic_per_seed():
    g = linear(BETA)
    for method in (subset_simulation, cross_entropy):
        a, b, c = method(g, D, seed=7), method(g, D, seed=7), method(g, D, seed=8)
        assert a.p_fail == b.p_fail and np.array_equal(a.failures_u, b.failures_u)
        assert a.p_fail != c.p_fail


@pytest.mark.parametrize("call, match", [
    (lambda g: subset_simulation(g, D, p0=0.6), "p0"),
    (lambda g: subset_simulation(g, D, p0=0.0), "p0"),
    (lambda g: subset_simulation(g, D, n_per_level=1005), "integer"),
    (lambda g: subset_simulation(g, D, n_per_level=5), "integer"),
    (lambda g: subset_simulation(g, D, max_levels=0), "max_levels"),
    (lambda g: subset_simulation(g, 0), "d must"),
    (lambda g: subset_simulation(g, D, batch_size=0), "batch_size"),
    (lambda g: subset_simulation(g, D, confidence=1.0), "confidence"),
    (lambda g: cross_entropy(g, D, rho=0.7), "rho"),
    (lambda g: cross_entropy(g, D, rho=0.1, n_per_level=5), "rho"),
    (lambda g: cross_entropy(g, D, n_final=1), "n_final"),
    (lambda g: cross_entropy(g, D, covariance="full"), "covariance"),
    (lambda g: monte_carlo(g, D, 0), "n must"),
    (lambda g: subset_simulation(lambda u: np.zeros(3), D), "values for a batch"),
    (lambda g: cross_entropy(lambda u: np.full(len(u), np.nan), D), "NaN"),
])
def test_invalid_options_raise_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call(linear(BETA))


def test_monte_carlo_and_brute_force_episodes():
    """Without failures plain Monte Carlo reports p = 0, an infinite CoV and the exact
    upper bound 1 - (alpha/2)^(1/n); the brute-force cost is (1 - p) / (p cov^2)."""
    r = monte_carlo(linear(BETA), D, 500, seed=0, batch_size=128)
    assert r.p_fail == 0 and math.isinf(r.cov) and r.most_likely_failure is None
    assert r.ci_low == 0 and r.ci_high == pytest.approx(1 - 0.025 ** (1 / 500))
    assert r.drivers() == [] and r.failures_u.shape == (0, D)
    assert brute_force_episodes(1e-6, 0.1) == pytest.approx(99_999_900, abs=1)
    assert brute_force_episodes(0.5, 1.0) == 1
    for p, cov in [(0.0, 0.1), (1.0, 0.1), (0.1, 0.0), (0.1, math.inf)]:
        with pytest.raises(ValueError):
            brute_force_episodes(p, cov)


def test_lockstep_gives_each_estimate_its_own_result_in_shared_batches():
    """Three subset simulations (betas 3, 3.5, 4; seeds 1-3) and one cross-entropy run in
    lockstep: each result equals the same estimate run alone (exactly: the same calls
    of g), and every round is one evaluation of all the estimates still running, so
    the rounds are as many as the longest estimate's calls, not their sum."""
    betas = (3.0, 3.5, 4.0)

    def subset_task(k):
        return lambda g: subset_simulation(g, D, n_per_level=500, seed=k + 1)

    alone, calls_alone = [], []
    for k, b in enumerate(betas):
        c = Counting(linear(b))
        alone.append(subset_simulation(c, D, n_per_level=500, seed=k + 1))
        calls_alone.append(len(c.sizes))
    alone.append(cross_entropy(linear(BETA), D, seed=0))
    rounds = []

    def evaluate_many(batch):
        rounds.append(sorted(batch))
        gs = [linear(b) for b in betas] + [linear(BETA)]
        return {i: gs[i](u) for i, u in batch.items()}

    tasks = [subset_task(k) for k in range(3)] + [lambda g: cross_entropy(g, D, seed=0)]
    done = []
    together = run_lockstep(tasks, evaluate_many, on_done=lambda i, r: done.append(i))
    for a, b in zip(alone, together):
        assert a.p_fail == b.p_fail and a.cov == b.cov and a.evaluations == b.evaluations
    assert sorted(done) == [0, 1, 2, 3]
    assert len(rounds) < sum(calls_alone) and rounds[0] == [0, 1, 2, 3]


def test_lockstep_stops_every_estimate_when_one_fails():
    """An estimate whose g raises stops the run with that error, not a hang."""
    def evaluate_many(batch):
        if 1 in batch:
            raise FloatingPointError("simulator blew up")
        return {i: linear(3.0)(u) for i, u in batch.items()}

    tasks = [lambda g: subset_simulation(g, D, n_per_level=200, seed=0)] * 2
    with pytest.raises(FloatingPointError, match="blew up"):
        run_lockstep(tasks, evaluate_many)


def test_cross_entropy_keeps_its_estimate_in_the_simulators_dimension():
    """d = 296 (the simulator's latent vector), three coordinates matter, p = 3e-2,
    300 samples a level as the studies use, seeds 0-9: every estimate within a factor
    1.5. The screen of unresolved coordinates does it: with every fitted mean kept,
    the elites' sampling noise shifted all 296 coordinates and 19 of 20 seeds
    estimated below 1e-3 of p (the simulator cross-check saw 1e-90 to 3e-8 against
    brute-force rates of 1.6-5 %). At p = 1e-4 the screen held the factor in 14 of 20
    seeds (unscreened: 0)."""
    d, p = 296, 3e-2
    a = np.zeros(d)
    a[:3] = [0.8, -0.5, 0.3]
    g = linear(float(stats.norm.isf(p)), a / np.linalg.norm(a))
    for seed in range(10):
        r = cross_entropy(g, d, n_per_level=300, n_final=1000, max_levels=5, seed=seed)
        assert p / FACTOR < r.p_fail < p * FACTOR, (seed, r.p_fail)


def test_cross_entropy_flags_an_estimate_its_weights_do_not_carry(monkeypatch):
    """The unscreened mean shift in d = 296 (every fitted coordinate kept) puts the
    final density off the failure region: seed 0 estimates p = 3e-2 below 1e-3 of p,
    and the result says it is not reliable (its failure terms' effective sample size
    is below 10), where the screened fit of the default is reliable and right."""
    # The module, not the function the package exports under the same name.
    ce = importlib.import_module("asal_batch.rare_event.cross_entropy")

    d, p = 296, 3e-2
    a = np.zeros(d)
    a[:3] = [0.8, -0.5, 0.3]
    g = linear(float(stats.norm.isf(p)), a / np.linalg.norm(a))
    good = cross_entropy(g, d, n_per_level=300, n_final=1000, max_levels=5, seed=0)
    assert good.reliable and not any("not reliable" in n for n in good.notes)
    monkeypatch.setattr(ce, "SHIFT_FALSE_PASSES", 1e9)  # z = 0: every coordinate kept
    bad = cross_entropy(g, d, n_per_level=300, n_final=1000, max_levels=5, seed=0)
    assert bad.p_fail < 1e-3 * p and not bad.reliable
    assert any("effective sample size" in n for n in bad.notes), bad.notes
    assert ce.effective_samples(np.zeros(4), np.array([True, True, False, False])) == pytest.approx(2.0)
