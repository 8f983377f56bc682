"""Failure probabilities too small to count: a study's ``[rare_event]`` table.

A ``[rare_event]`` study estimates, per study point and install, the probability
that an episode fails, ``P(limit_state < 0)``, with subset simulation or
cross-entropy importance sampling (:mod:`asal_batch.rare_event`) instead of
running ``episodes`` plain episodes::

    [rare_event]
    method = "subset"            # or "cross_entropy"
    installs = "69,73,77"        # default: the study's installs
    p0 = 0.1                     # conditional probability of a level (subset)
    episodes_per_level = 1000    # episodes of each level
    max_levels = 6               # levels before the method reports a bound
    final_episodes = 1000        # cross-entropy's final importance-sampling run

The episodes come from latent vectors (:mod:`asal_batch.latent`): every
episode-level draw is a coordinate of ``u ~ N(0, I)``, which the samplers
propose, perturb and weight, run through the same compiled batch functions as
any study (:meth:`asal_batch.runner.Runner.run_latent_batch`). The per-image
sensor noise and the per-move robot repeatability are not in ``u``: every
evaluation draws them afresh from its own episode key (an episode index past
:data:`EPISODE_BASE`). For subset simulation that is an independence proposal
of the noise inside each Markov step, which leaves the joint distribution
invariant (the step is accepted when the episode stays in the level's failure
domain); for importance sampling the noise keeps its own distribution and its
weight is 1.

Results (in the results directory): ``failure_probability.csv`` (one row per
install and point), ``rare_failures.parquet`` (the failing episodes found, their
outcome rows with their latent vectors), ``rare_levels.csv`` and
``rare_levels.parquet`` (each level's threshold and limit-state values),
``rare_drivers.csv`` (the most likely failure point's leading coordinates),
and the figures ``failure_probability.png`` and ``rare_levels.png``. Each
finished (point, install) is kept under ``rare/``, so ``--resume`` goes on
where an interrupted run stopped.

All installs of a study point run in lockstep (:func:`estimate_installs`,
:func:`asal_batch.rare_event.run_lockstep`): one install's Markov step is a few
dozen episodes, so the steps of every install share batches of up to the
study's ``batch_size``; each estimate is exactly what it would be alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import tqdm

from asal_batch import rare_event as R
from asal_batch.latent import latent_dim, latent_frame, latent_names
from asal_batch.study import distributed as D
from asal_batch.study.config import resolve_plan
from asal_batch.study.rare_spec import KEYS, METHODS, RareEvent, parse_rare_event
from asal_batch.study.store import study_hash
from asal_batch.study.sweep import point_configs
from asal_batch.tables import markdown_table

__all__ = ["EPISODE_BASE", "KEYS", "METHODS", "N_DRIVERS", "EpisodeLimitState", "RareEvent", "default_shapes",
           "estimate", "estimate_installs", "parse_rare_event", "rare_report", "run_rare_event", "run_rare_group"]

#: Episode indices of rare-event evaluations start here (their keys draw the sensor
#: noise); choice: 2^24, past any plain study's episodes (at most 10^6 a point).
EPISODE_BASE = 1 << 24
#: Widest failure-probability figure [in]; choice: a page width at 120 dpi.
MAX_FIGURE_WIDTH_IN = 16.0
#: Leading latent coordinates reported per install (``rare_drivers.csv``). choice.
N_DRIVERS = 8


class EpisodeLimitState:
    """``g(u)`` of one install at one study point: episodes from latent vectors.

    Every evaluated episode gets a fresh episode index (fresh sensor noise), and
    the outcome rows of failing episodes are kept with their latent vectors.
    Called alone it runs its own batches (padded to one of a few fixed shapes,
    one compile each); in :func:`estimate_installs` the calls of every install of
    a point are merged into shared batches by :class:`_PointBatches`.
    """

    def __init__(self, runner, cfg, install: int, seed: int, point: int, backend: str, shapes: tuple[int, ...]):
        self.runner, self.cfg, self.row, self.install = runner, cfg, install - 1, install
        self.seed, self.point, self.backend = seed, point, backend
        self.shapes = tuple(sorted(set(shapes)))
        self.count = 0
        self.failures: list[pd.DataFrame] = []

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return _PointBatches(self.runner, self.cfg, self.seed, self.point, self.backend, self.shapes,
                             [self])({0: u})[0]

    def take(self, n: int) -> np.ndarray:
        """The episode indices of the next ``n`` evaluations (each a fresh sensor-noise key)."""
        episodes = EPISODE_BASE + self.count + np.arange(n, dtype=np.int64)
        self.count += n
        return episodes

    def absorb(self, u: np.ndarray, df: pd.DataFrame) -> np.ndarray:
        """The limit state of evaluated rows ``df`` (of latent vectors ``u``); keeps the failures."""
        ls = df["limit_state"].to_numpy(float)
        bad = ls < 0
        if bad.any():
            lat = latent_frame(u[bad], self.runner.table_np.influence.shape[-1])
            self.failures.append(pd.concat([df[bad].reset_index(drop=True), lat], axis=1))
        return ls


class _PointBatches:
    """Evaluates the ``g`` calls of several installs of one study point as shared batches.

    ``{i: u_i}`` -> ``{i: g_i}``: the rows of every call, in increasing ``i``, cut
    into batches of at most the largest shape, each padded to the smallest shape
    that holds it (the padding repeats the last row and is dropped).
    """

    def __init__(self, runner, cfg, seed: int, point: int, backend: str, shapes: tuple[int, ...],
                 states: list[EpisodeLimitState], on_batch=None):
        self.runner, self.cfg, self.seed, self.point, self.backend = runner, cfg, seed, point, backend
        self.shapes = tuple(sorted(set(shapes)))
        self.states, self.on_batch = states, on_batch

    def __call__(self, calls: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        ids = sorted(calls)
        us = [np.asarray(calls[i], np.float32) for i in ids]
        sizes = [len(u) for u in us]
        u = np.concatenate(us)
        rows = np.concatenate([np.full(n, self.states[i].row, np.int32) for i, n in zip(ids, sizes)])
        episodes = np.concatenate([self.states[i].take(n) for i, n in zip(ids, sizes)])
        frames = []
        for start in range(0, len(u), self.shapes[-1]):
            stop = min(start + self.shapes[-1], len(u))
            n = stop - start
            size = next(s for s in self.shapes if s >= n)
            pick = np.concatenate([np.arange(start, stop), np.full(size - n, stop - 1)])
            frames.append(self.runner.run_latent_batch(self.cfg, rows[pick], episodes[pick].astype(np.int32),
                                                       u[pick], self.seed, self.point, self.backend).iloc[:n])
            if self.on_batch is not None:
                self.on_batch(n)
        df = pd.concat(frames, ignore_index=True)
        out, at = {}, 0
        for i, n, ui in zip(ids, sizes, us):
            out[i] = self.states[i].absorb(ui, df.iloc[at:at + n].reset_index(drop=True))
            at += n
        return out


def default_shapes(spec: RareEvent, installs: int, batch_size: int) -> tuple[int, ...]:
    """The padded batch sizes of a point's calls, each at most ``batch_size``: one Markov
    step of one install's chains, the step of all ``installs``, and a level of all of them."""
    chains = max(1, int(round(spec.episodes_per_level * spec.p0)))
    cap = max(1, int(batch_size))

    def whole(rows: int) -> int:  # a multiple of the chains where it fits: whole Markov steps a batch
        n = min(installs * rows, cap)
        return n - n % chains if n >= chains else n

    return tuple(sorted({min(chains, cap), whole(chains), whole(spec.episodes_per_level)}))


def _method(spec: RareEvent, g, d: int, rng_seed: int):
    if spec.method == "subset":
        return R.subset_simulation(g, d, p0=spec.p0, n_per_level=spec.episodes_per_level,
                                   max_levels=spec.max_levels, seed=rng_seed)
    return R.cross_entropy(g, d, rho=spec.p0, n_per_level=spec.episodes_per_level, n_final=spec.final_episodes,
                           max_levels=spec.max_levels, seed=rng_seed)


def _rng_seed(seed: int, point: int, install: int) -> int:
    """The estimator's seed of one (point, install): independent of which others run with it."""
    return int(seed) * 1_000_003 + 7919 * int(point) + int(install)


def estimate(runner, cfg, spec: RareEvent, install: int, seed: int, point: int, backend: str,
             batch_shapes: tuple[int, ...] | None = None):
    """Run the rare-event method for one install and point.

    ``batch_shapes``: the padded batch sizes of the calls (default: the chains of a
    Markov step and a whole level, two compiles); one shape that an earlier run
    compiled saves both (tests pass the shape of their other runs).

    Returns:
        ``(result, g)``: the :class:`~asal_batch.rare_event.RareEventResult` and the
        :class:`EpisodeLimitState` (its failing episodes and the episodes it ran).
    """
    d = latent_dim(runner.table_np.influence.shape[-1])
    g = EpisodeLimitState(runner, cfg, install, seed, point, backend,
                          shapes=batch_shapes or default_shapes(spec, 1, spec.episodes_per_level))
    return _method(spec, g, d, _rng_seed(seed, point, install)), g


def estimate_installs(runner, cfg, spec: RareEvent, installs: list[int], seed: int, point: int, backend: str,
                      batch_shapes: tuple[int, ...], on_done=None, on_batch=None):
    """Run the rare-event method for several installs of one point in lockstep.

    Each install's estimate runs as in :func:`estimate` (the same seed, the same
    episode indices, so the same result but for the batch it shared), and every
    round of their calls is one set of batches of ``batch_shapes``
    (:func:`asal_batch.rare_event.run_lockstep`): a Markov step of 30 chains
    becomes a batch of 30 chains of every install.

    Args:
        on_done: ``(install, result, g)`` as each install finishes (to save it).
        on_batch: Called with the episodes of every batch run (a progress bar).

    Returns:
        ``[(result, g)]`` per install, in order.
    """
    d = latent_dim(runner.table_np.influence.shape[-1])
    states = [EpisodeLimitState(runner, cfg, i, seed, point, backend, batch_shapes) for i in installs]
    batches = _PointBatches(runner, cfg, seed, point, backend, batch_shapes, states, on_batch)
    tasks = [lambda g, i=i: _method(spec, g, d, _rng_seed(seed, point, i)) for i in installs]
    done = None if on_done is None else (lambda k, result: on_done(installs[k], result, states[k]))
    results = R.run_lockstep(tasks, batches, on_done=done)
    return list(zip(results, states))


def result_row(result, install: int, point: int, episodes: int) -> dict:
    """One row of ``failure_probability.csv``."""
    p, cov = float(result.p_fail), float(result.cov)
    brute = R.brute_force_episodes(p, cov) if p > 0 and math.isfinite(cov) and cov > 0 else math.nan
    return {"install": install, "point": point, "p_fail": p, "ci_low": float(result.ci_low),
            "ci_high": float(result.ci_high), "cov": cov, "episodes": int(episodes), "method": result.method,
            "reached": bool(result.reached), "levels": len(result.levels),
            "brute_force_episodes": brute, "reliable": bool(result.reliable), "notes": " ".join(result.notes)}


def unit_path(out: Path, point: int, install: int) -> Path:
    """Folder of one finished (point, install) unit under ``out/rare``."""
    return out / "rare" / f"point{point:04d}_install{install:03d}"


def save_unit(out: Path, point: int, install: int, result, g: EpisodeLimitState, names: list[str]) -> dict:
    """Write one unit's row, levels, drivers and failures; returns its row."""
    folder = unit_path(out, point, install)
    tmp = folder.with_name(folder.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    row = result_row(result, install, point, g.count)
    levels = [{"point": point, "install": install, "level": i + 1, "threshold": float(lv.threshold),
               "evaluations": int(lv.evaluations), "g": np.asarray(lv.g, float).tolist()}
              for i, lv in enumerate(result.levels)]
    drivers = []
    # The most likely failure (the failing vector nearest the origin), and the mean of the
    # failures, which scatters less in the many coordinates that do not matter.
    for of in ("most_likely", "mean"):
        for rank, drv in enumerate(result.drivers(names=names, top=N_DRIVERS, of=of), start=1):
            drivers.append({"point": point, "install": install, "of": of, "rank": rank, **drv._asdict()})
    (tmp / "unit.json").write_text(json.dumps({"row": row, "levels": levels, "drivers": drivers}))
    fails = pd.concat(g.failures, ignore_index=True) if g.failures else pd.DataFrame()
    fails.to_parquet(tmp / "failures.parquet", index=False)
    os.replace(tmp, folder)  # a unit is there whole or not at all
    return row


def load_unit(out: Path, point: int, install: int) -> dict | None:
    """A finished unit's record, or None."""
    path = unit_path(out, point, install) / "unit.json"
    return json.loads(path.read_text()) if path.exists() else None


def run_rare_event(study, out: str | os.PathLike, resume: bool, log, progress: bool | None = None,
                   batch_shapes: tuple[int, ...] | None = None, cluster=None) -> dict:
    """Estimate every (point, install) of a ``[rare_event]`` study; write its files.

    Args:
        study: The :class:`~asal_batch.study.config.Study` (with ``rare_event``).
        out: Results directory (new or empty, or with ``resume`` an interrupted one).
        resume: Keep the finished units under ``out/rare`` and run the rest.
        log: Called with status lines.
        progress: Progress bar on stderr (None: on a terminal only).
        batch_shapes: Padded batch sizes of the episode calls (default:
            :func:`default_shapes` with the study's ``batch_size``).
        cluster: A connected :class:`~asal_batch.study.distributed.StudyCluster`
            (None: this process): each point's installs are split into one
            lockstep group per worker, and every unit is the one a local run gives.

    Returns:
        ``{"table": failure_probability DataFrame, "paths": [...], "episodes": int}``.

    Raises:
        ValueError: When ``out`` is not empty and ``resume`` is not set.
    """
    # The runner loads JAX and MuJoCo: imported when a rare-event study runs, not when one loads.
    from asal_batch.runner import Runner

    spec = study.rare_event
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        raise ValueError(f"{out} is not empty: pick another --out, or --resume an interrupted run there")
    out.mkdir(parents=True, exist_ok=True)
    plan = study.plan()
    installs = study.install_numbers(plan) if spec.installs is None else _installs(spec.installs, plan, study)
    configs = point_configs(study)
    runners: dict = {}  # one per gravity scale: the plan (scenarios, sag) depends on it

    def runner_of(cfg):
        if cfg.gravity_scale not in runners:
            runners[cfg.gravity_scale] = Runner(resolve_plan(study.script, cfg.gravity_scale),
                                                noise_params=study.camera_model())
        return runners[cfg.gravity_scale]

    units = [(p, i) for p in range(len(configs)) for i in installs]
    todo = [(p, i) for p, i in units if not (resume and load_unit(out, p, i) is not None)]
    t0, ran = time.perf_counter(), 0
    where = f"on {cluster.describe()}" if cluster is not None else f"backend {study.backend}"
    log(f"{study.name}: [rare_event] {spec.method}, {len(units)} units ({len(installs)} installs x "
        f"{len(configs)} points, {len(units) - len(todo)} already done), {spec.episodes_per_level} episodes "
        f"a level, the installs of a point in lockstep, {where} -> {out}")
    bar = tqdm.tqdm(total=len(todo) * _most_episodes(spec), desc=study.name, unit="episode",
                    disable=None if progress is None else not progress)

    def finished(row: dict) -> None:
        nonlocal ran
        ran += row["episodes"]
        log(f"{study.name}: point {row['point']} install {row['install']}: p_fail {row['p_fail']:.3g} "
            f"[{row['ci_low']:.3g}, {row['ci_high']:.3g}], cov {row['cov']:.2f}, "
            f"{row['episodes']} episodes{'' if row['reached'] else ' (upper bound)'}")

    try:
        if cluster is not None:
            _run_on_cluster(cluster, study, out, todo, batch_shapes, finished, bar)
        else:
            names = latent_names(runner_of(configs[0]).table_np.influence.shape[-1])
            for point in range(len(configs)):
                group = [i for p, i in todo if p == point]
                if group:
                    estimate_installs(runner_of(configs[point]), configs[point], spec, group, study.seed, point,
                                      study.backend, batch_shapes or default_shapes(spec, len(group), study.batch_size),
                                      on_done=lambda i, r, g, p=point: finished(save_unit(out, p, i, r, g, names)),
                                      on_batch=bar.update)
    finally:
        bar.close()
    paths = write_rare_outputs(out, units)
    table = pd.read_csv(out / "failure_probability.csv")
    log(f"{study.name}: {ran} episodes run in {time.perf_counter() - t0:.1f} s")
    return {"table": table, "paths": paths, "episodes": int(table["episodes"].sum())}


def _run_on_cluster(cluster, study, out: Path, todo, batch_shapes, finished, bar) -> None:
    """Run the units on a Dask cluster: each point's installs split into one lockstep group per
    worker (:func:`run_rare_group`), each unit saved by its worker as it finishes."""
    digest = study_hash(study, study.batch_size)
    D.write_rare_marker(os.fspath(out), digest)
    job = D.PartJob(study_toml=study.to_toml(), study_hash=digest, batch_size=study.batch_size,
                    root=os.path.abspath(out))
    workers = max(1, cluster.n_workers)
    calls = []
    for point in sorted({p for p, _ in todo}):
        group = [i for p, i in todo if p == point]
        for k, chunk in enumerate(np.array_split(np.array(group), min(workers, len(group)))):
            installs = [int(i) for i in chunk]
            calls.append((f"rare-p{point:05d}-g{k:03d}", f"point {point}, installs {installs[0]}-{installs[-1]}",
                          (job, point, installs, batch_shapes)))

    def on_result(rows: list[dict]) -> None:
        for row in rows:
            finished(row)
            bar.update(row["episodes"])

    cluster.run_calls(run_rare_group, calls, on_result)


def run_rare_group(job, point: int, installs: list[int], batch_shapes: tuple[int, ...] | None = None) -> list[dict]:
    """A cluster task: the estimates of several installs of one point, in lockstep.

    The worker rebuilds the study from the job's TOML (checked against the client's
    hash), takes its process's cached runner, and saves every unit into the shared
    results directory as it finishes (so an interrupted run resumes from them).

    Returns:
        The units' ``failure_probability.csv`` rows.
    """
    # Whatever a task prints goes to stderr: a local worker shares the client's stdout.
    with contextlib.redirect_stdout(sys.stderr):
        study, _, configs = D.job_study(job)
        cfg, spec = configs[point], study.rare_event
        runner = D.job_runner(study, cfg)
        names = latent_names(runner.table_np.influence.shape[-1])
        rows: list[dict] = []
        estimate_installs(runner, cfg, spec, list(installs), study.seed, point, study.backend,
                          batch_shapes or default_shapes(spec, len(installs), study.batch_size),
                          on_done=lambda i, r, g: rows.append(save_unit(Path(job.root), point, i, r, g, names)))
        return rows


def _most_episodes(spec: RareEvent) -> int:
    """The most episodes one unit can cost (every level used): the progress bar's total."""
    n = spec.episodes_per_level
    if spec.method == "subset":
        return n + (spec.max_levels - 1) * (n - max(1, int(round(n * spec.p0))))
    return spec.max_levels * n + spec.final_episodes


def _installs(spec: str, plan, study) -> list[int]:
    """The install numbers of ``[rare_event] installs``, checked like ``[study] installs``."""
    return dataclasses.replace(study, installs=spec).install_numbers(plan)


def write_rare_outputs(out: Path, units) -> list[str]:
    """Gather the finished units into the result tables and figures."""
    rows, levels, drivers, fails = [], [], [], []
    for point, install in units:
        rec = load_unit(out, point, install)
        if rec is None:
            continue
        rows.append({"reliable": True, "notes": "", **rec["row"]})  # units saved before the flag: no warning
        drivers += rec["drivers"]
        for lv in rec["levels"]:
            levels.append(lv)
        f = pd.read_parquet(unit_path(out, point, install) / "failures.parquet")
        if len(f):
            fails.append(f)
    table = pd.DataFrame(rows, columns=["install", "point", "p_fail", "ci_low", "ci_high", "cov", "episodes",
                                        "method", "reached", "levels", "brute_force_episodes", "reliable",
                                        "notes"])
    paths = [out / "failure_probability.csv", out / "rare_levels.csv", out / "rare_levels.parquet",
             out / "rare_drivers.csv", out / "rare_failures.parquet"]
    table.to_csv(paths[0], index=False)
    lv = pd.DataFrame([{k: v for k, v in r.items() if k != "g"} for r in levels])
    lv.to_csv(paths[1], index=False)
    long = pd.DataFrame([{"point": r["point"], "install": r["install"], "level": r["level"], "limit_state": x}
                         for r in levels for x in r["g"]])
    long.to_parquet(paths[2], index=False)
    pd.DataFrame(drivers).to_csv(paths[3], index=False)
    (pd.concat(fails, ignore_index=True) if fails else pd.DataFrame()).to_parquet(paths[4], index=False)
    paths += plot_rare(out, table, long)
    return [str(p) for p in paths]


def plot_rare(out: Path, table: pd.DataFrame, long: pd.DataFrame) -> list[Path]:
    """``failure_probability.png`` (log scale, intervals) and ``rare_levels.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    if len(table):
        n = len(table)
        fig, ax = plt.subplots(figsize=(min(MAX_FIGURE_WIDTH_IN, max(5.0, 0.25 * n + 2)), 3.6))
        x = np.arange(n)
        p = table["p_fail"].to_numpy(float)
        lo, hi = table["ci_low"].to_numpy(float), table["ci_high"].to_numpy(float)
        bound = ~table["reached"].to_numpy(bool)
        est = ~bound & (p > 0)
        # The axis starts a decade below the lowest estimate's interval: an upper bound
        # (ci_low = 0) is a marker at its value with a short arrow down, not a bar to the floor.
        lowest = np.nanmin(np.where(est, lo, np.where(p > 0, p, np.nan))) if (p > 0).any() else 1e-12
        floor = max(1e-12, 0.1 * lowest)
        pp = np.maximum(p, floor)
        ms = 4 if n <= 40 else 3
        ax.errorbar(x[est], pp[est], yerr=[pp[est] - np.maximum(lo[est], floor), np.maximum(hi[est], floor) - pp[est]],
                    fmt="o", ms=ms, capsize=2, color="C0", label="estimate, 95 % interval")
        if bound.any():
            ax.errorbar(x[bound], pp[bound], yerr=[pp[bound] * 0.6, np.zeros(bound.sum())], uplims=False,
                        lolims=True, fmt="none", ecolor="C3", capsize=0, lw=0.8)
            ax.scatter(x[bound], pp[bound], marker="v", s=4 * ms * ms, color="C3", zorder=3,
                       label="upper bound (failure level not reached)")
        shaky = ~table["reliable"].fillna(True).to_numpy(bool)
        if shaky.any():
            ax.scatter(x[shaky], pp[shaky], marker="x", s=60, color="0.3", zorder=4,
                       label="not reliable (degenerate weights)")
        ax.set_ylim(bottom=floor)
        ax.set_yscale("log")
        labels = [f"{i}" if len(set(table['point'])) == 1 else f"{i}/p{q}"
                  for i, q in zip(table["install"], table["point"])]
        step = 1 if n <= 60 else 2  # every other label where a hundred would overlap
        ax.set_xticks(x[::step], labels[::step], rotation=90, fontsize=7 if n <= 60 else 6)
        ax.set_xlabel("install")
        ax.set_ylabel("P(failure) per episode")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"Failure probability per install ({table['method'].iloc[0]}, 95 % intervals)", fontsize=9)
        fig.tight_layout()
        paths.append(out / "failure_probability.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    if len(long):
        keys = list(long.groupby(["point", "install"]).groups)[:6]
        fig, axes = plt.subplots(len(keys), 1, figsize=(6, 1.8 * len(keys) + 0.5), squeeze=False)
        for ax, (point, install) in zip(axes[:, 0], keys):
            sub = long[(long.point == point) & (long.install == install)]
            for level, grp in sub.groupby("level"):
                ax.hist(grp["limit_state"], bins=40, histtype="step", label=f"level {level}")
            ax.axvline(0.0, color="k", lw=1)
            ax.set_ylabel(f"install {install}", fontsize=8)
            ax.legend(fontsize=6, loc="upper right")
        axes[-1, 0].set_xlabel("limit_state (< 0: failure)")
        fig.suptitle("Limit-state distribution of each level", fontsize=9)
        fig.tight_layout()
        paths.append(out / "rare_levels.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def rare_report(results_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> dict[str, str]:
    """``report.md`` of a ``[rare_event]`` results directory (``asal-batch report`` calls it).

    The failure probability per install and point with its interval, CoV, the
    episodes it cost and what brute force would need for the same CoV; the most
    likely failure point's leading latent coordinates; the figures.

    Returns:
        Relative path in ``out_dir`` -> the path written.
    """
    root = Path(results_dir)
    out = Path(out_dir) if out_dir is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    table = pd.read_csv(root / "failure_probability.csv")
    drivers = pd.read_csv(root / "rare_drivers.csv") if (root / "rare_drivers.csv").stat().st_size > 1 else None
    shown = table.assign(**{c: table[c].map(lambda v: f"{v:.3g}") for c in ("p_fail", "ci_low", "ci_high", "cov")})
    notes = shown.pop("notes").astype(object).where(lambda v: v.notna(), "") if "notes" in shown \
        else pd.Series("", index=shown.index)
    lines = [f"# Failure probability: {root.name}", "",
             "P(limit_state < 0) per episode, estimated by rare-event sampling (`asal_batch.study.rare`); "
             "`brute_force_episodes` is what plain Monte Carlo would need for the same CoV; "
             "`reached = False` marks an upper bound (the failure level was not reached in `max_levels`); "
             "`reliable = False` an estimate the method itself distrusts (`notes` says why).", "",
             markdown_table(shown), ""]
    said = [(r.install, r.point, n) for r, n in zip(table.itertuples(), notes) if n]
    if said:
        lines += ["Notes of the methods:", ""] + [f"* install {i}, point {p}: {n}" for i, p, n in said] + [""]
    for fig in ("failure_probability.png", "rare_levels.png"):
        if (root / fig).exists():
            lines += [f"![{fig}](../{fig})" if out.parent == root else f"![{fig}]({(root / fig).resolve()})", ""]
    if drivers is not None and len(drivers):
        lines += ["## What the most likely failure looks like", "",
                  "The leading coordinates of the failing latent vector nearest the origin (`of = most_likely`) "
                  "and of the mean failing vector (`of = mean`, less noisy in the coordinates that do not "
                  "matter), in standard deviations of each input; `importance` is its share of the squared "
                  "distance from the origin:", "",
                  markdown_table(drivers[["point", "install", "of", "rank", "name", "value", "importance"]]
                                 .assign(value=lambda d: d["value"].map(lambda v: f"{v:+.2f}"),
                                         importance=lambda d: d["importance"].map(lambda v: f"{v:.2f}"))), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return {"report.md": str(path)}
