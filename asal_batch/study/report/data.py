"""A results directory as the report reads it, and the per-capture errors.

:func:`load_run` reads the outcome table, the manifest and the resolved
``study.toml`` beside them (sweep factors and each point's configuration);
:func:`capture_errors` turns the outcome table into one row per finger pair that
closed. The helpers here label points and pool rows for the tables and figures.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from asal_batch import constants as C
from asal_batch.plants.capture_table import axis_half_widths, boundary_table
from asal_batch.rare_event.result import clopper_pearson
from asal_batch.study.config import load_study
from asal_batch.study.store import StoreError, load_results, read_manifest
from asal_batch.study.summary import INTERVENTIONS, SCENARIO_ORDER, wilson_interval

#: Tool axes of the capture errors.
AXES = ("x", "y", "z")
#: The paper's capture zones, per side [in] (paper §3).
PAPER_MARGIN_IN = {"x": C.CAPTURE_MARGIN_X_IN, "y": C.CAPTURE_MARGIN_Y_IN, "z": C.CAPTURE_MARGIN_Z_IN}
#: Percentile of |capture error| compared with the capture zone (3 sigma of a normal error).
CAPTURE_PERCENTILE = 99.7
#: Confidence of every interval of the report (two-sided; the zero-failure bound is one-sided).
CONFIDENCE = 0.95


@dataclasses.dataclass
class RunData:
    """A results directory read for the report.

    Attributes:
        root: The results directory.
        df: The outcome table (:func:`asal_batch.study.store.load_results`).
        manifest: The run's manifest.
        name: Study name.
        description: Study description ("" when unknown).
        method: Sweep method, or ``None`` for a single point (or an unknown study).
        factors: Swept EpisodeConfig fields, in file order.
        levels: Grid values of each factor in file order (empty for sampled sweeps).
        points: Point index -> the overrides of that point (only points with rows).
        configs: Point index -> its EpisodeConfig (empty when study.toml is unknown).
        notes: What the reader of the report should know about the data.
        sweep: The study's :class:`~asal_batch.study.sweep.Sweep` (``None`` for a
            single point or an unknown study): the ranges of a Saltelli design.
        seed: The study seed (0 when unknown), which also seeds the report's bootstraps.
    """

    root: Path
    df: pd.DataFrame
    manifest: dict
    name: str
    description: str
    method: str | None
    factors: list[str]
    levels: dict[str, tuple]
    points: dict[int, dict]
    configs: dict[int, Any]
    notes: list[str]
    sweep: Any = None
    seed: int = 0

    @property
    def multi_factor(self) -> bool:
        """A sweep the sensitivity indices apply to: sampled, or a grid of >= 2 factors."""
        if self.method is None or not self.factors:
            return False
        return self.method != "grid" or len(self.factors) >= 2

    def margin(self, point: int, axis: str) -> float:
        """The capture half-width [in] along ``axis`` at ``point``: the smaller of the
        two signs of the zone the contact physics gives that point's finger and
        receptacle geometry (the paper's when the point's configuration is unknown)."""
        cfg = self.configs.get(point)
        if cfg is None:
            return PAPER_MARGIN_IN[axis]
        widths = axis_half_widths(boundary_table(cfg.capture_geometry()))
        return float(widths["xyz".index(axis)].min())


def load_run(results_dir: str | os.PathLike, allow_partial: bool = False) -> RunData:
    """Read a results directory: the outcome table, the manifest and the resolved study.

    Args:
        results_dir: Directory written by ``asal-batch run``.
        allow_partial: Accept a run that has not finished (its completed batches).

    Returns:
        The :class:`RunData`.

    Raises:
        StoreError: When the directory does not exist, is no results directory, is
            incomplete (without ``allow_partial``), or its study.toml disagrees with
            its manifest.
    """
    root = Path(results_dir)
    if not root.exists():
        raise StoreError(f"results directory {str(root)!r} does not exist")
    if not root.is_dir():
        raise StoreError(f"{str(root)!r} is a file, not a results directory")
    manifest = read_manifest(root)
    expected = manifest["points"] * manifest["batches_per_point"]
    if len(manifest["parts"]) < expected and not allow_partial:
        raise StoreError(f"{root}: the run is incomplete ({len(manifest['parts'])} of {expected} batches); "
                         "continue it with asal-batch run STUDY.toml --resume, or report what is there "
                         "with --partial")
    df = load_results(root, allow_partial=allow_partial)
    notes = []
    if len(manifest["parts"]) < expected:
        notes.append(f"The run is incomplete: {len(manifest['parts'])} of {expected} batches are reported.")

    study, study_path = None, root / "study.toml"
    if study_path.is_file():
        try:
            study = load_study(study_path)
        except ValueError as exc:
            notes.append(f"`study.toml` could not be loaded ({exc}); sweep factors are unknown and the paper's "
                         "capture margins are assumed.")
    else:
        notes.append("There is no `study.toml` (it is written when the run completes); sweep factors are "
                     "unknown and the paper's capture margins are assumed.")
    present = sorted(int(p) for p in df["point"].unique())
    if study is not None:
        all_points = study.points()
        if study.name != manifest.get("study"):
            raise StoreError(f"{study_path} is the study {study.name!r} but {root / 'manifest.json'} holds "
                             f"{manifest.get('study')!r}: the two come from different runs")
        if len(all_points) != manifest["points"]:
            raise StoreError(f"{study_path} describes {len(all_points)} study points but {root / 'manifest.json'} "
                             f"{manifest['points']}: the two come from different runs")
        points = {p: all_points[p] for p in present}
        configs = {p: study.config.replace(**all_points[p]) for p in present}
        sweep = study.sweep
        method = sweep.method if sweep is not None else None
        factors = [name for name, _ in sweep.factors] if sweep is not None else []
        levels = {name: tuple(v) for name, v in sweep.factors} if sweep is not None and method == "grid" else {}
        name, description = study.name, study.description
    else:
        points = {p: {} for p in present}
        configs, method, factors, levels, sweep = {}, None, [], {}, None
        name, description = str(manifest.get("study", root.name)), ""
    return RunData(root=root, df=df, manifest=manifest, name=name, description=description, method=method,
                   factors=factors, levels=levels, points=points, configs=configs, notes=notes, sweep=sweep,
                   seed=int(study.seed) if study is not None else 0)


#: Unit of an EpisodeConfig field, by the end of its name: the config states lengths
#: without a suffix in metres (``robot_bias_sigma = 0.25 * IN``), others name their unit.
_UNIT_SUFFIXES = (("_in", "in"), ("_rate_deg", "deg/s"), ("_deg", "deg"), ("_px", "px"), ("_time", "s"), ("_sigma", "m"), ("_length", "m"))


def factor_label(name: str) -> str:
    """An axis label for a swept factor: its name and, where its name gives it, its unit.

    ``"camera_mount_sigma [m]"``, ``"vee_groove_width_in [in]"``; a factor without
    a unit (a probability, a category, a scale) keeps its bare name.
    """
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return f"{name} [{unit}]"
    return name


def fmt_value(v: Any) -> str:
    """A factor value for a label: floats to 4 significant digits."""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def point_label(run: RunData, point: int) -> str:
    """``"3: lighting='fixed', fixed_intensity=1.5"``: a point and its overrides."""
    over = run.points.get(point, {})
    desc = ", ".join(f"{k}={fmt_value(v)}" for k, v in over.items())
    return f"{point}: {desc}" if desc else f"point {point}"


def capture_errors(df: pd.DataFrame) -> pd.DataFrame:
    """The absolute capture errors of every finger pair that closed, one row per capture.

    Args:
        df: The outcome table.

    Returns:
        Columns ``point``, ``install``, ``episode``, ``scenario``, ``side`` (``l``/``r``)
        and ``x``, ``y``, ``z``: |receptacle - finger centre| [in] when those fingers
        closed. A side without a receptacle holds NaN in the outcome table and a side
        whose fingers never closed (the episode failed before the grasp) keeps the
        grasp state's initial zeros on all three axes: neither is a capture, and both
        are left out.
    """
    frames = []
    for side in "lr":
        cols = [f"capture_err_{a}_{side}_in" for a in AXES]
        if not all(c in df.columns for c in cols):
            continue
        e = df[cols].to_numpy(float)
        ok = np.isfinite(e).all(axis=1) & (e != 0.0).any(axis=1)
        sub = df.loc[ok, ["point", "install", "episode", "scenario"]].copy()
        sub["side"] = side
        for a, col in zip(AXES, cols):
            sub[a] = np.abs(df.loc[ok, col].to_numpy(float))
        frames.append(sub)
    if not frames:
        return pd.DataFrame(columns=["point", "install", "episode", "scenario", "side", *AXES])
    return pd.concat(frames, ignore_index=True).sort_values(["point", "episode", "side"], kind="stable")


def ordered_scenarios(values) -> list[str]:
    """The scenarios among ``values`` in the paper's order; others follow, sorted."""
    present = set(values)
    return [s for s in SCENARIO_ORDER if s in present] + sorted(present - set(SCENARIO_ORDER))


def with_factors(run: RunData, frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` (with a ``point`` column) with the factor columns inserted after it."""
    frame = frame.copy()
    for k, f in enumerate(run.factors):
        frame.insert(1 + k, f, [run.points[int(p)].get(f) for p in frame["point"]])
    return frame


def pooled_success(g: pd.DataFrame) -> dict:
    """Episodes, successes and success % (with its 95 % Wilson interval) of rows pooled."""
    k, n = int(g["successes"].sum()), int(g["episodes"].sum())
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_pct": 100.0 * k / n if n else math.nan,
            "ci_low_pct": 100.0 * lo, "ci_high_pct": 100.0 * hi}


def failure_probability(failures: int, episodes: int, confidence: float = CONFIDENCE) -> dict:
    """P(failure) per episode from a count, with its exact (Clopper-Pearson) intervals.

    Clopper-Pearson rather than Wilson because at the few failures of these runs it
    never under-covers and it is exact at zero failures, where a log axis needs a
    bound and not a point.

    Args:
        failures: Failed episodes.
        episodes: Episodes (0 gives NaN throughout).
        confidence: Of the two-sided interval, and of the one-sided upper bound.

    Returns:
        ``failures``, ``p_fail`` (the fraction failed), ``p_fail_ci_low`` and
        ``p_fail_ci_high`` (the two-sided interval) and ``p_fail_upper`` (the
        one-sided upper bound, ``1 - (1 - confidence)^(1/n)`` at zero failures: the
        "rule of three", about 3/n at 95 %).
    """
    k, n = int(failures), int(episodes)
    if n <= 0:
        return {"failures": k, "p_fail": math.nan, "p_fail_ci_low": math.nan, "p_fail_ci_high": math.nan,
                "p_fail_upper": math.nan}
    lo, hi = clopper_pearson(k, n, confidence)
    # The one-sided bound at level c is the upper end of the two-sided interval at 2c - 1.
    upper = clopper_pearson(k, n, 2 * confidence - 1)[1]
    return {"failures": k, "p_fail": k / n, "p_fail_ci_low": lo, "p_fail_ci_high": hi, "p_fail_upper": upper}


def mean_interval(values, counts: bool = False, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """The mean of per-episode values and its two-sided Student-t interval.

    Args:
        values: One value per episode (interventions, robot time).
        counts: The values are counts (>= 0): the interval is clipped at 0, and when
            every count is 0 (the t interval would have zero width) its upper end is
            the exact Poisson bound of a total of zero, ``chi2(1 - alpha/2, 2) / 2 / n``
            (3.7/n at 95 %), the counterpart of Clopper-Pearson at zero failures.
        confidence: Of the interval.

    Returns:
        ``(mean, low, high)``; NaN bounds for fewer than two values (NaN throughout for none).
    """
    v = np.asarray(values, float)
    n = v.size
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    alpha = 1 - confidence
    if counts and not np.any(v):
        return mean, 0.0, float(stats.chi2.ppf(1 - alpha / 2, 2) / 2 / n)
    if n < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(1 - alpha / 2, n - 1) * v.std(ddof=1) / math.sqrt(n))
    lo = mean - half
    return mean, max(lo, 0.0) if counts else lo, mean + half


def interventions_per_episode(df: pd.DataFrame) -> pd.Series:
    """Operator interventions of every kind (confirm, manual id, assist, abort) per episode row."""
    return sum(df[f"interventions_{k}"].astype(float) for k in INTERVENTIONS)


def episode_stats(g: pd.DataFrame) -> dict:
    """Failure probability and workload of a set of episodes (outcome rows), with intervals.

    Args:
        g: Outcome rows (of one point, one scenario of a point, or points pooled).

    Returns:
        ``episodes``, :func:`failure_probability` of the failed episodes,
        ``interventions_per_episode`` with ``interventions_ci_low`` /
        ``interventions_ci_high`` and ``robot_time_mean_s`` with
        ``robot_time_ci_low_s`` / ``robot_time_ci_high_s`` (:func:`mean_interval`,
        95 %).
    """
    n = len(g)
    row = {"episodes": n, **failure_probability(n - int(g["success"].sum()), n)}
    m, lo, hi = mean_interval(interventions_per_episode(g), counts=True)
    row.update(interventions_per_episode=m, interventions_ci_low=lo, interventions_ci_high=hi)
    m, lo, hi = mean_interval(g["robot_time_s"].astype(float))
    row.update(robot_time_mean_s=m, robot_time_ci_low_s=lo, robot_time_ci_high_s=hi)
    return row
