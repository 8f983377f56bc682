"""SALib's sensitivity indices: which sweep factors, and which drawn inputs, drive the outcome.

* :func:`saltelli_indices`: Sobol' S1, ST and S2 with bootstrap intervals of the
  point-level outputs of a ``method = "saltelli"`` sweep (``SALib.analyze.sobol``).
* :func:`episode_indices`: SALib's given-data delta, S1, RBD-FAST and PAWN indices
  over the *episodes* of any run, of the drawn inputs (:func:`drawn_inputs`)
  against ``limit_state`` or success.

Hand-written here, around SALib: the sampling-noise share of a Saltelli design's
outputs (``noise_var``), the dummy input and delta screening of
:func:`episode_indices`, and guards for SALib's global side effects. The
hand-written point-level estimator of the other sweeps is
:mod:`asal_batch.study.sensitivity`.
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

from asal_batch.study.sensitivity import is_numeric

# -- SALib: Sobol' indices of a Saltelli design; given-data indices of the episodes ----------

#: Bootstrap resamples behind SALib's confidence intervals (SALib's default).
N_RESAMPLES = 100
#: Level of SALib's confidence intervals: ``*_conf`` is the half-width of this interval.
CONF_LEVEL = 0.95


def _salib_seed(seed: int) -> int:
    # SALib's sobol and delta read ``if seed:``: 0 would mean "unseeded", and a report
    # of a study with seed 0 would change its intervals on every run.
    return int(seed) + 1


def saltelli_indices(points: pd.DataFrame, problem: dict, outputs: Sequence[str],
                     noise_var: dict | None = None, seed: int = 0, num_resamples: int = N_RESAMPLES,
                     conf_level: float = CONF_LEVEL) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Sobol' indices of point-level outputs of a Saltelli design (``SALib.analyze.sobol``).

    Args:
        points: One row per design point in the design's order (the study points of a
            ``method = "saltelli"`` sweep, point 0 first), with the output columns.
        problem: The SALib problem of the design
            (:meth:`~asal_batch.study.sweep.Sweep.salib_problem`).
        outputs: Output columns.
        noise_var: Output -> the variance of a point's value from its finite episodes
            alone (its sampling noise, averaged over the points), when known.
        seed: Seed of SALib's bootstrap, so a report is reproducible.
        num_resamples: Bootstrap resamples of the confidence intervals.
        conf_level: Level of the intervals.

    Returns:
        ``(first_total, second)``. ``first_total``: one row per (output, factor) with
        ``output``, ``factor``, ``points``, ``S1``, ``S1_conf``, ``ST``, ``ST_conf``
        (``*_conf``: half-width of the interval), ``noise_share`` (``noise_var`` over
        the variance of the output across the points) and ``note``. ``second``: one
        row per (output, factor pair) with ``S2`` and ``S2_conf``.

        Each point's value is a mean over finitely many episodes, and the points draw
        independent episodes: that noise acts like an input of its own that every
        row of the design changes, so each factor's ``ST`` holds about
        ``noise_share`` even when the factor does nothing, and ``sum(S1)`` falls
        short of 1 by about as much.

    Raises:
        ValueError: When a column is missing or the rows are not ``N * (2D + 2)``.
    """
    from SALib.analyze import sobol as salib_sobol  # imported here: only saltelli reports need it

    names, d = list(problem["names"]), int(problem["num_vars"])
    missing = [c for c in outputs if c not in points.columns]
    if missing:
        raise ValueError(f"the point table lacks column(s) {', '.join(missing)}")
    if len(points) == 0 or len(points) % (2 * d + 2):
        raise ValueError(f"a Saltelli design of {d} factors has N x {2 * d + 2} points, not {len(points)}")
    first_rows, second_rows = [], []
    for out in outputs:
        y = pd.to_numeric(points[out], errors="coerce").to_numpy(float)
        res, note = None, ""
        n_bad = int((~np.isfinite(y)).sum())
        if n_bad:
            note = f"missing at {n_bad} of {y.size} points (the estimators need every point of the design)"
        elif np.ptp(y) <= 1e-12 * max(1.0, float(np.abs(y).max())):
            note = "output does not vary across the points"
        else:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                res = salib_sobol.analyze(problem, y, calc_second_order=True, num_resamples=num_resamples,
                                          conf_level=conf_level, seed=_salib_seed(seed))
            note = "; ".join(sorted({str(w.message).strip() for w in caught}))
        nv = (noise_var or {}).get(out, math.nan)
        share = float(nv / np.var(y)) if res is not None and math.isfinite(nv) else math.nan
        for j, f in enumerate(names):
            get = (lambda k: float(res[k][j])) if res is not None else (lambda k: math.nan)
            first_rows.append({"output": out, "factor": f, "points": y.size, "S1": get("S1"),
                               "S1_conf": get("S1_conf"), "ST": get("ST"), "ST_conf": get("ST_conf"),
                               "noise_share": share, "note": note})
        for j, k in itertools.combinations(range(d), 2):
            s2, c2 = (float(res["S2"][j, k]), float(res["S2_conf"][j, k])) if res is not None else (math.nan,) * 2
            second_rows.append({"output": out, "factor_1": names[j], "factor_2": names[k], "S2": s2,
                                "S2_conf": c2, "note": note})
    return (pd.DataFrame(first_rows, columns=["output", "factor", "points", "S1", "S1_conf", "ST", "ST_conf",
                                              "noise_share", "note"]),
            pd.DataFrame(second_rows, columns=["output", "factor_1", "factor_2", "S2", "S2_conf", "note"]))


#: The runner's drawn parameters: ``p_<name>_<j>`` (:func:`asal_batch.runner.outcome_frame`).
DRAWN_PREFIX = "p_"
#: Other drawn inputs of the episode table: failed lamps and knocked-loose masks (counts).
DRAWN_COUNTS = ("lamps_failed", "masks_misaligned")
#: The continuous episode outcome, >= 0 for a success, < 0 for a failure.
LIMIT_STATE = "limit_state"
#: Name of the dummy input in :func:`episode_indices` (independent noise: the chance yardstick).
DUMMY = "(dummy: independent noise)"
#: Most episodes :func:`episode_indices` uses (a seeded random subset beyond), and the
#: fewest: PAWN's 10 slices and delta's classes need about 10 episodes each, RBD-FAST
#: many more than its 2 x 10 harmonics.
MAX_EPISODES = 4000
MIN_EPISODES = 100
#: Inputs that get the delta index, the episodes of each of its estimates and its
#: bootstrap resamples: its kernel densities cost about episodes x resamples x 2 (SALib's
#: raw and balanced bootstraps) per input, a second or more each on a 2-core machine.
MAX_DELTA_INPUTS = 6
DELTA_EPISODES = 1000
DELTA_RESAMPLES = 50


def drawn_inputs(episodes: pd.DataFrame) -> list[str]:
    """The columns of an episode table that are drawn inputs, per the documented rule.

    The rule: a column is an input when it is one of the runner's drawn parameters
    (its name starts with ``p_``) or a count of drawn events (:data:`DRAWN_COUNTS`),
    holds numbers (not bools), is finite in every episode and takes at least two
    values. Outcome columns (success, failure, interventions, times, errors,
    ``limit_state``) are never inputs: they result from the draws.

    Args:
        episodes: One row per episode.

    Returns:
        The input columns in table order.
    """
    out = []
    for c in episodes.columns:
        if not (str(c).startswith(DRAWN_PREFIX) or c in DRAWN_COUNTS) or not is_numeric(episodes[c]):
            continue
        v = episodes[c].to_numpy(float)
        if np.all(np.isfinite(v)) and np.ptp(v) > 0:
            out.append(c)
    return out


def episode_output(episodes: pd.DataFrame) -> str:
    """The episode outcome to explain: ``limit_state`` when the table has it, else ``success``."""
    if LIMIT_STATE in episodes.columns and np.isfinite(pd.to_numeric(episodes[LIMIT_STATE],
                                                                     errors="coerce")).any():
        return LIMIT_STATE
    return "success"


@contextlib.contextmanager
def _salib_side_effects():
    """Undo what ``SALib.analyze.delta`` changes globally: numpy's seed and warning settings."""
    state, fmt = np.random.get_state(), warnings.formatwarning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield caught
        finally:
            np.random.set_state(state)
            warnings.formatwarning = fmt


def episode_indices(episodes: pd.DataFrame, inputs: Sequence[str] | None = None, output: str | None = None,
                    seed: int = 0, num_resamples: int = N_RESAMPLES, max_episodes: int = MAX_EPISODES,
                    max_delta_inputs: int = MAX_DELTA_INPUTS, delta_episodes: int = DELTA_EPISODES,
                    delta_resamples: int = DELTA_RESAMPLES, conf_level: float = CONF_LEVEL) -> pd.DataFrame:
    """Which drawn inputs drive an episode outcome: SALib's given-data indices over episodes.

    Every episode is one draw of the inputs and one outcome, so one run with no
    designed sampling answers "which random inputs bring episodes nearest to
    failure". The indices, all SALib's (``*_conf``: half-width of the bootstrap
    interval at ``conf_level``):

    * ``S1``: first-order index from equal-count classes of the input
      (``SALib.analyze.delta``, ``method="sobol"``);
    * ``rbd_fast_S1`` (``SALib.analyze.rbd_fast``), an independent first-order estimate;
    * ``pawn_median``, ``pawn_max`` (``SALib.analyze.pawn``): Kolmogorov-Smirnov
      distances of the outcome's distribution in slices of the input from its
      distribution in all (SALib gives no interval);
    * ``delta``: Borgonovo's moment-independent delta (``SALib.analyze.delta``,
      bias-reduced, Plischke et al. 2013), with its ``raw`` bootstrap, which keeps
      the inputs' own distribution (``delta_balanced``: SALib's bootstrap balanced
      over the input's range). Its kernel densities make it the costly one: only
      the ``max_delta_inputs`` inputs ranked best by any of the three indices above
      get it, on ``delta_episodes`` episodes. SALib (1.6) takes the point estimate
      from one bootstrap resample, so another seed moves it by about ``delta_conf``:
      read close deltas as tied.

    A dummy input of independent uniform noise (:data:`DUMMY`) is analysed with the
    others: what it reaches is chance, and ``above_dummy`` says that an input's
    interval lies wholly above the dummy's. Delta skips the classes where the
    outcome does not vary, which breaks it on a 0/1 outcome: for ``success`` it is
    left out and the inputs are ranked by ``S1``; for a continuous outcome such as
    ``limit_state`` by ``delta``, the inputs screened out of it after (by ``pawn_median``).

    Args:
        episodes: One row per episode (of any number of study points, pooled).
        inputs: Input columns; ``None`` for :func:`drawn_inputs`.
        output: Output column; ``None`` for :func:`episode_output` (``success``
            enters as 0/1).
        seed: Seed of the subsets, the dummy and SALib's bootstraps.
        num_resamples: Bootstrap resamples (but delta's).
        max_episodes: Use a seeded random subset of this many episodes beyond it.
        max_delta_inputs: Inputs that get ``delta``.
        delta_episodes: Episodes of each delta estimate and resample.
        delta_resamples: Bootstrap resamples of delta.
        conf_level: Level of the intervals.

    Returns:
        One row per input and the dummy, best first: ``rank``, ``input``, ``output``,
        ``episodes``, ``index`` and ``index_conf`` (the ranking index), ``ranked_by``,
        ``above_dummy``, the indices above and ``note`` (SALib's notes). Empty when
        there is no input, fewer than :data:`MIN_EPISODES` episodes with finite
        values, or the output does not vary.

    Raises:
        ValueError: When a named column is missing.
    """
    from SALib.analyze import delta as salib_delta, pawn as salib_pawn, rbd_fast as salib_rbd

    inputs = drawn_inputs(episodes) if inputs is None else list(inputs)
    output = episode_output(episodes) if output is None else output
    missing = [c for c in [*inputs, output] if c not in episodes.columns]
    if missing:
        raise ValueError(f"the episode table lacks column(s) {', '.join(missing)}")
    y = pd.to_numeric(episodes[output].astype(float), errors="coerce").to_numpy(float)
    x = episodes[inputs].to_numpy(float) if inputs else np.empty((len(episodes), 0))
    ok = np.isfinite(y) & np.isfinite(x).all(axis=1)
    x, y = x[ok], y[ok]
    rng = np.random.default_rng(seed)
    if y.size > max_episodes:
        keep = np.sort(rng.choice(y.size, max_episodes, replace=False))
        x, y = x[keep], y[keep]
    if not inputs or y.size < MIN_EPISODES or np.ptp(y) == 0:
        return pd.DataFrame(columns=_EPISODE_COLUMNS)
    names = [*inputs, DUMMY]
    x = np.column_stack([x, rng.random(y.size)])

    def problem(cols):
        # Plain names for SALib, which refuses some suffixes (``_conf``, ``_raw``) in its own.
        return {"num_vars": len(cols), "names": [f"x{j}" for j in cols],
                "bounds": [[float(x[:, j].min()), float(x[:, j].max())] for j in cols]}

    every = list(range(len(names)))
    binary = np.unique(y).size <= 2
    out = pd.DataFrame({"input": names, "output": output, "episodes": y.size})
    for k in ("delta", "delta_conf", "delta_balanced", "delta_balanced_conf"):
        out[k] = math.nan
    notes = [""] * len(names)
    with _salib_side_effects():
        s = salib_delta.analyze(problem(every), x, y, num_resamples=num_resamples, conf_level=conf_level,
                                seed=_salib_seed(seed), method="sobol")
        r = salib_rbd.analyze(problem(every), x, y, num_resamples=num_resamples, conf_level=conf_level, seed=seed)
        p = salib_pawn.analyze(problem(every), x, y)
        out["S1"], out["S1_conf"] = s["S1"], s["S1_conf"]
        out["rbd_fast_S1"], out["rbd_fast_S1_conf"] = np.asarray(r["S1"], float), np.asarray(r["S1_conf"], float)
        out["pawn_median"], out["pawn_max"] = p["median"], p["maximum"]
        if binary:
            notes = ["0/1 outcome: no delta (its kernel densities need a continuous outcome)"] * len(names)
        else:
            # The screen: an input's best rank among the three cheap indices, so that one
            # strong by any of them (S1 sees the mean, PAWN the whole distribution) gets delta.
            cheap = out[["S1", "rbd_fast_S1", "pawn_median"]].iloc[:-1]
            best = cheap.rank(ascending=False, na_option="bottom").min(axis=1).to_numpy()
            order = np.lexsort((-cheap["pawn_median"].fillna(-1.0).to_numpy(), best))
            chosen = sorted(order[:max_delta_inputs].tolist()) + [len(names) - 1]
            for j in every:
                notes[j] = (f"screened out of delta (not among the {max_delta_inputs} best ranked by S1, "
                            "rbd_fast_S1 or pawn_median)")
            for j in chosen:
                # Shifted above 0: SALib's third bootstrap, "step" (x <= 0 against x > 0, an
                # input switched off or on), means nothing for a signed draw and would cost
                # a third of the time; delta depends on the ranks and range of x alone.
                # One input a call, seeded by its column: its value does not depend on
                # which other inputs the screen chose.
                xd = x[:, [j]] - x[:, j].min() + 1.0
                d = salib_delta.analyze(problem([j]), xd, y, num_resamples=delta_resamples,
                                        conf_level=conf_level, seed=_salib_seed(seed) + j,
                                        y_resamples=min(y.size, delta_episodes), method="delta")
                for k, key in (("delta", "delta_raw"), ("delta_balanced", "delta_balanced")):
                    out.loc[j, k], out.loc[j, f"{k}_conf"] = d[key][0], d[f"{key}_conf"][0]
                # SALib leaves "notes" out when every input failed (too few episodes, say).
                note = (d.get("notes") or ["delta failed (SALib gave no note)"])[0]
                notes[j] = _STEP_NOTE.sub("", note).strip().rstrip(";")
    out["note"] = notes
    key = "S1" if binary else "delta"
    out["ranked_by"], out["index"], out["index_conf"] = key, out[key], out[f"{key}_conf"]
    if not binary:
        out.loc[out["index"].isna(), "ranked_by"] = "pawn_median (no delta)"
    dummy = out.iloc[-1]
    above = (out["index"] - out["index_conf"]) > (dummy["index"] + dummy["index_conf"])
    out["above_dummy"] = [bool(a) if math.isfinite(i) else None for a, i in zip(above[:-1], out["index"])] + [None]
    out = out.sort_values(["index", "pawn_median"], ascending=False, kind="stable", na_position="last")
    out.insert(0, "rank", np.arange(1, len(out) + 1))
    return out[_EPISODE_COLUMNS].reset_index(drop=True)


#: SALib's note that it skipped the "step" bootstrap (see the shift in episode_indices).
_STEP_NOTE = re.compile(r"Step: too few samples\.[^;]*;")
_EPISODE_COLUMNS = ["rank", "input", "output", "episodes", "index", "index_conf", "ranked_by", "above_dummy",
                    "delta", "delta_conf", "delta_balanced", "delta_balanced_conf", "S1", "S1_conf", "rbd_fast_S1",
                    "rbd_fast_S1_conf", "pawn_median", "pawn_max", "note"]
