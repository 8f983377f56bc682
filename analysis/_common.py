"""Shared code of the study-specific analysis scripts (``analysis/<study>.py``).

Each script reads a results directory written by ``asal-batch run`` in two calls,
:func:`asal_batch.study.store.load_results` (the outcome table, one row per
episode, with its ``point`` column) and
:func:`asal_batch.study.config.load_study` on the ``study.toml`` copy beside it
(whose :meth:`~asal_batch.study.config.Study.points` say what each point
changed), reduces the table to one row per study point with :func:`point_table`,
prints it and draws one or two figures. Success rates carry 95 % Wilson score
intervals (:func:`asal_batch.study.summary.wilson_interval`): near 100 % the plain
normal interval would reach past 100 % or have zero width.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: the scripts run headless

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from asal_batch import constants as K
from asal_batch.study.config import load_study
from asal_batch.study.store import load_results
from asal_batch.study.summary import INTERVENTIONS, SCENARIO_ORDER, wilson_interval

#: Axes of the capture zone, as in the outcome table's ``capture_err_<axis>_<side>_in``.
AXES = ("x", "y", "z")
#: Capture margin of each axis in the paper (§3), [in]; the EpisodeConfig defaults.
PAPER_MARGIN_IN = {"x": K.CAPTURE_MARGIN_X_IN, "y": K.CAPTURE_MARGIN_Y_IN, "z": K.CAPTURE_MARGIN_Z_IN}
#: One colour per axis, the same in every figure.
AXIS_COLOURS = {"x": "tab:blue", "y": "tab:orange", "z": "tab:green"}


def parse_args(description: str, argv=None, many: bool = False) -> argparse.Namespace:
    """The command line every analysis script takes: ``RESULTS_DIR [--out DIR]``.

    Args:
        description: The script's one-line purpose (shown by ``--help``).
        argv: Arguments without the program name (``None``: ``sys.argv[1:]``).
        many: Accept several results directories (one per study), not one.

    Returns:
        The namespace: ``results`` (a list when ``many``) and ``out`` (the folder
        for the figures; by default the (first) results directory).
    """
    p = argparse.ArgumentParser(description=description)
    if many:
        p.add_argument("results", nargs="+", metavar="RESULTS_DIR",
                       help="results directories written by asal-batch run")
    else:
        p.add_argument("results", metavar="RESULTS_DIR", help="results directory written by asal-batch run")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder for the figures (default: the results directory)")
    args = p.parse_args(argv)
    first = args.results[0] if many else args.results
    args.out = Path(args.out or first)
    return args


def load(results_dir: str | os.PathLike):
    """The outcome table of a study run, with the sweep factors of each episode's point.

    Args:
        results_dir: Results directory of ``asal-batch run``.

    Returns:
        ``(df, study, points)``: the outcome table with one column per sweep factor
        added (the value at the episode's point), the :class:`Study` as run, and
        its list of points (factor -> value dicts).
    """
    results_dir = Path(results_dir)
    df = load_results(results_dir)
    study = load_study(results_dir / "study.toml")
    points = study.points()
    n_seen = int(df["point"].max()) + 1
    if n_seen != len(points):
        raise SystemExit(f"{results_dir}: the table has {n_seen} points, the study {len(points)}")
    for name in factors(points):
        df[name] = df["point"].map({i: p[name] for i, p in enumerate(points)})
    return df, study, points


def factors(points: list[dict]) -> list[str]:
    """The names of the sweep factors, in file order (empty without a sweep)."""
    return list(points[0]) if points else []


def max_abs_capture_err(df: pd.DataFrame, axis: str) -> pd.Series:
    """Largest |capture error| of the two ends of each episode along one axis [in].

    An end without a receptacle (single installs) is NaN in the table and is skipped;
    an episode that never reached the grasp has NaN at both ends.
    """
    cols = [f"capture_err_{axis}_{side}_in" for side in "lr"]
    return df[cols].abs().max(axis=1, skipna=True)


def outcome_row(g: pd.DataFrame) -> dict:
    """Success (with its Wilson interval), failures, interventions and time of a group."""
    k, n = int(g["success"].sum()), len(g)
    lo, hi = wilson_interval(k, n)
    fails = g.loc[~g["success"], "failure"].value_counts()
    row = {
        "episodes": n, "successes": k, "success": k / n, "ci_low": lo, "ci_high": hi,
        "failures": ", ".join(f"{name} {count}" for name, count in fails.items()) or "-",
        "interventions": float(sum(g[f"interventions_{kind}"].mean() for kind in INTERVENTIONS)),
        **{kind: float(g[f"interventions_{kind}"].mean()) for kind in INTERVENTIONS},
        "robot_time_mean_s": float(g["robot_time_s"].mean()),
        "robot_time_p95_s": float(g["robot_time_s"].quantile(0.95)),
    }
    for axis in AXES:
        row[f"capture_err_{axis}_p95_in"] = float(max_abs_capture_err(g, axis).quantile(0.95))
    return row


def point_table(df: pd.DataFrame, points: list[dict], by: list[str] | None = None) -> pd.DataFrame:
    """One row per study point (and per ``by`` group): factors, then :func:`outcome_row`.

    Args:
        df: Outcome table from :func:`load`.
        points: The study's points.
        by: Further columns to split each point by (e.g. ``["scenario"]``).
    """
    keys = ["point", *(by or [])]
    rows = []
    for key, g in df.groupby(keys, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        head = dict(zip(keys, key))
        rows.append({**head, **points[int(head["point"])], **outcome_row(g)})
    table = pd.DataFrame(rows)
    if by and "scenario" in by:
        order = {s: i for i, s in enumerate(SCENARIO_ORDER)}
        table = table.sort_values(["point", "scenario"], key=lambda c: c.map(order) if c.name == "scenario" else c)
    return table.reset_index(drop=True)


def fill_factor(frame: pd.DataFrame, study, name: str) -> pd.DataFrame:
    """Give ``frame`` the column ``name`` from the study's ``[config]`` when the study
    did not sweep it (every row then has the configured value); returns ``frame``."""
    if name not in frame:
        frame[name] = getattr(study.config, name)
    return frame


def print_table(table: pd.DataFrame, columns: list[str], title: str) -> None:
    """Print selected columns of a point table, rates in per cent."""
    shown = table[columns].copy()
    for c in ("success", "ci_low", "ci_high"):
        if c in shown:
            shown[c] = (100 * shown[c]).round(2)
    shown = shown.rename(columns={"success": "success %", "ci_low": "95% CI low", "ci_high": "95% CI high"})
    print(f"== {title}")
    with pd.option_context("display.width", 200, "display.max_columns", 50, "display.max_colwidth", 60):
        print(shown.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()


def success_errorbar(ax, x, table: pd.DataFrame, label: str | None = None, **kwargs):
    """Plot success % with its 95 % Wilson interval as error bars against ``x``."""
    y = 100 * table["success"].to_numpy(float)
    lo = 100 * table["ci_low"].to_numpy(float)
    hi = 100 * table["ci_high"].to_numpy(float)
    kwargs.setdefault("marker", "o")
    kwargs.setdefault("capsize", 3)
    return ax.errorbar(x, y, yerr=[y - lo, hi - y], label=label, **kwargs)


def success_axis(ax, table: pd.DataFrame) -> None:
    """Label a success-rate axis and set its range to show the intervals."""
    low = float(100 * table["ci_low"].min())
    ax.set_ylim(max(0.0, min(low, 98.0) - 2.0), 100.5)
    ax.set_ylabel("success % (95 % Wilson interval)")
    ax.grid(True, alpha=0.3)


def figure(ncols: int = 1, width: float = 6.0, height: float = 4.2):
    """A new figure with ``ncols`` panels side by side."""
    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height), squeeze=False)
    return fig, list(axes[0])


def caption(study, n_episodes: int) -> str:
    """A figure subtitle: the study, its installs and episodes."""
    return f"{study.name}: installs {study.installs}, {study.episodes} episodes per install and point ({n_episodes} in all)"


def save(fig, out: Path, name: str) -> Path:
    """Write a figure as PNG (150 dpi) into ``out`` and close it; returns the path."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    print(f"wrote {path}")
    return path


def require_factors(points: list[dict], needed: set[str], script: str) -> None:
    """Stop with a one-line message when the study did not sweep the factors a script reads."""
    missing = needed - set(factors(points))
    if missing:
        print(f"{script}: error: this study does not sweep {', '.join(sorted(missing))} "
              f"(its factors: {', '.join(factors(points)) or 'none'})", file=sys.stderr)
        raise SystemExit(2)


def axis_values(table: pd.DataFrame, column: str) -> np.ndarray:
    """The values of a numeric factor column as floats (for an x axis)."""
    return table[column].to_numpy(float)


def margin_consumed_axis(ax, x, table: pd.DataFrame, xlabel: str) -> None:
    """Plot the 95th-percentile |capture error| of each axis as a share of its paper margin.

    Args:
        ax: Matplotlib axes.
        x: Factor values of the rows of ``table``.
        table: :func:`point_table` rows (``capture_err_<axis>_p95_in`` columns).
        xlabel: Label of the factor axis.
    """
    for axis in AXES:
        ax.plot(x, 100 * table[f"capture_err_{axis}_p95_in"] / PAPER_MARGIN_IN[axis], "-o",
                color=AXIS_COLOURS[axis], label=f"{axis.upper()} (margin +/-{PAPER_MARGIN_IN[axis]} in)")
    ax.axhline(100, color="k", lw=1, ls=":")
    ax.set_ylim(0, 110)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("95th pct |capture error| / paper margin [%]")
    ax.set_title("Capture margin consumed")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
