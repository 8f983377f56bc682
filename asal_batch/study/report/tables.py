"""The tables of a study report, as DataFrames and as the Markdown views report.md shows.

:func:`report_tables` computes every table per study point from the outcome table
(the rates and intervals of :mod:`asal_batch.study.summary`), the capture errors
(:func:`~asal_batch.study.report.data.capture_errors`), the paper comparison
(:mod:`asal_batch.study.report.paper`) and the sensitivity indices
(:mod:`asal_batch.study.sensitivity`): SALib's Sobol' indices for a
``method = "saltelli"`` sweep, the binned given-data indices for other multi-factor
sweeps, and SALib's given-data indices of the drawn inputs over the episodes
whenever the episode table has them. :func:`table_views` picks the columns and
digits of each table's Markdown view.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from asal_batch.study import salib
from asal_batch.study import sensitivity as sens
from asal_batch.study.report.data import (
    AXES,
    CAPTURE_PERCENTILE,
    PAPER_MARGIN_IN,
    RunData,
    capture_errors,
    episode_stats,
    interventions_per_episode,
    ordered_scenarios,
    with_factors,
)
from asal_batch.study.report.paper import paper_comparison
from asal_batch.study.summary import INTERVENTIONS, summary_tables

#: Installs listed in report.md as the weakest (the CSV lists all).
N_WEAKEST = 10
#: Point-level outputs whose sensitivity to the factors is estimated.
SENSITIVITY_OUTPUTS = ("success_pct", "limit_state_mean", "interventions_per_episode", "robot_time_mean_s",
                       "max_err_x_in", "max_err_y_in", "max_err_z_in", "p997_err_y_over_margin")
#: Point-level outputs that are means over the point's episodes: output -> the
#: per-episode values (from the outcome table) it averages, for its sampling noise.
_EPISODE_MEANS = {
    "success_pct": lambda df: 100.0 * df["success"].astype(float),
    "limit_state_mean": lambda df: df[salib.LIMIT_STATE].astype(float),
    "interventions_per_episode": interventions_per_episode,
    "robot_time_mean_s": lambda df: df["robot_time_s"].astype(float),
}
#: Drawn inputs listed in report.md (the CSV lists all).
N_DRIVERS = 15
#: Columns counted in whole numbers.
_COUNTS = ("installs", "episodes", "successes")
_MARGIN_COLUMNS = ["point", "scenario", "axis", "captures", "margin_in", "paper_margin_in", "mean_abs_err_in",
                   "p997_abs_err_in", "max_abs_err_in", "p997_over_margin", "beyond_margin_pct"]


def report_tables(run: RunData) -> dict[str, pd.DataFrame]:
    """Every table of the report, as DataFrames (numbers unformatted).

    Args:
        run: From :func:`~asal_batch.study.report.data.load_run`.

    Returns:
        ``success_by_point`` (one row per point: factors, episodes, successes,
        success % with its 95 % Wilson interval, failures and P(failure) per
        episode with its 95 % Clopper-Pearson interval and one-sided upper bound,
        interventions per episode and robot time with their 95 % intervals,
        capture margins and the largest and 99.7th-percentile capture errors;
        :func:`~asal_batch.study.report.data.episode_stats`),
        ``success_by_scenario`` (per point and scenario, ``all`` included, the same
        rates and intervals),
        ``installs`` (per point and install), ``failures`` (per point, scenario and
        cause: count, share of episodes %, description), ``interventions`` and
        ``robot_time`` (per point and scenario), ``capture_margins`` (per point,
        scenario and axis), ``truss`` (per point, only when every install of the
        truss ran), ``paper_comparison``; ``sobol`` and ``sobol_second_order``
        (:func:`~asal_batch.study.salib.saltelli_indices`, a complete
        ``saltelli`` sweep) or ``sensitivity`` (other multi-factor sweeps); and
        ``episode_drivers`` (:func:`~asal_batch.study.salib.episode_indices`,
        when the outcome table has drawn inputs and the outcome varies). An
        incomplete Saltelli design, or too few episodes to rank the drawn inputs,
        gets a note in ``run.notes`` instead.

    Raises:
        ValueError: When the outcome table lacks a column the summary needs.
    """
    errs = capture_errors(run.df)
    rows = _per_point_rows(run, errs)
    points = with_factors(run, pd.DataFrame(rows["points"]))
    scen = with_factors(run, pd.DataFrame(rows["scenarios"]))
    for c in _COUNTS:
        points[c] = points[c].astype(int)
        scen[c] = scen[c].astype(int)
    installs = with_factors(run, pd.concat(rows["installs"], ignore_index=True))
    failures = with_factors(run, pd.DataFrame(
        rows["failures"], columns=["point", "scenario", "failure", "count", "pct_of_episodes", "message"]))

    base = ["point", *run.factors, "scenario", "episodes"]
    inter_cols = [f"{k}_per_episode" for k in INTERVENTIONS] + ["interventions_per_episode"]
    interventions = scen[base + inter_cols].copy()
    robot_time = scen[base + ["robot_time_mean_s", "robot_time_p95_s", "approach_steps_mean",
                              "search_steps_mean"]].copy()

    tables = {"success_by_point": points, "success_by_scenario": scen, "installs": installs,
              "failures": failures, "interventions": interventions, "robot_time": robot_time,
              "capture_margins": _margin_table(run, errs)}
    if rows["truss"]:
        tables["truss"] = with_factors(run, pd.DataFrame(rows["truss"]))
    tables["paper_comparison"] = paper_comparison(run, errs)
    outputs = [o for o in SENSITIVITY_OUTPUTS if o in points.columns]
    if run.method == "saltelli" and run.sweep is not None:
        if len(points) == run.sweep.n_points:
            tables["sobol"], tables["sobol_second_order"] = salib.saltelli_indices(
                points, run.sweep.salib_problem(), outputs, noise_var=_noise_variances(run.df, outputs),
                seed=run.seed)
        else:
            run.notes.append(f"The Saltelli design is incomplete ({len(points)} of {run.sweep.n_points} points "
                             "ran): its Sobol' indices need every point and are left out.")
    elif run.multi_factor and len(points) >= 3:
        # Grid levels are the classes: each level's mean is then exactly E[Y | X_i = level].
        tables["sensitivity"] = sens.sensitivity_table(points, run.factors, outputs, discrete=list(run.levels))
    inputs = salib.drawn_inputs(run.df)
    if inputs and len(run.df) < salib.MIN_EPISODES:
        run.notes.append(f"The drawn inputs are not ranked: their given-data indices need at least "
                         f"{salib.MIN_EPISODES} episodes, and the run has {len(run.df)}.")
    elif inputs:
        drivers = salib.episode_indices(run.df, inputs, salib.episode_output(run.df), seed=run.seed)
        if len(drivers):
            tables["episode_drivers"] = drivers
    return tables


def _noise_variances(df: pd.DataFrame, outputs) -> dict[str, float]:
    """Per point-level mean, the variance of its estimate from the episodes alone.

    Every point runs the same installs with the same episodes each, so the
    installs are strata of the design, not noise: a point's mean varies from one
    draw of its episodes to the next only by the spread within each install,
    ``sum_i n_i var_i / n^2``. (The plain ``var / n`` over all the point's episodes
    also counts the differences between installs, for robot time 25 s against
    44 s, and put the noise above the whole variance across the points.) Where an
    install has a single episode its spread is unknown and the point falls back to
    ``var / n``, which can only overstate the noise. Averaged over the points it is
    the sampling noise that every row of a Saltelli design carries
    (:func:`~asal_batch.study.salib.saltelli_indices`).
    """
    out = {}
    for name in outputs:
        if name not in _EPISODE_MEANS:
            continue
        values = _EPISODE_MEANS[name](df)
        per_point = []
        for _, idx in df.groupby("point").groups.items():
            v = values.loc[idx]
            n = len(v)
            if n < 2:
                continue
            strata = v.groupby(df.loc[idx, "install"])
            sizes = strata.count()
            if (sizes >= 2).all():
                per_point.append(float((sizes * strata.var(ddof=1)).sum()) / n ** 2)
            else:
                per_point.append(float(v.var(ddof=1)) / n)
        if per_point:
            out[name] = float(np.mean(per_point))
    return out


def _per_point_rows(run: RunData, errs: pd.DataFrame) -> dict[str, list]:
    """The rows of the per-point tables, from each point's :func:`summary_tables`.

    Returns:
        ``points`` (one dict per point, with its capture errors against its
        margins), ``scenarios``, ``installs`` (DataFrames), ``failures`` and ``truss``.
    """
    df = run.df
    out: dict[str, list] = {"points": [], "scenarios": [], "installs": [], "failures": [], "truss": []}
    for p in run.points:
        t = summary_tables(df[df["point"] == p].reset_index(drop=True))
        o = t["outcomes"]
        row = {"point": p, **o.loc["all"].to_dict()}
        at_p = df[df["point"] == p]
        _add_stats(row, at_p)
        if salib.LIMIT_STATE in df.columns:
            row["limit_state_mean"] = float(pd.to_numeric(df.loc[df["point"] == p, salib.LIMIT_STATE]).mean())
        e = errs[errs["point"] == p]
        for a in AXES:
            m = run.margin(p, a)
            row[f"margin_{a}_in"] = m
            row[f"max_err_{a}_in"] = float(e[a].max()) if len(e) else math.nan
            q = float(np.percentile(e[a], CAPTURE_PERCENTILE)) if len(e) else math.nan
            row[f"p997_err_{a}_in"] = q
            row[f"p997_err_{a}_over_margin"] = q / m
        out["points"].append(row)
        for s, r in o.iterrows():
            srow = {"point": p, "scenario": s, **r.to_dict()}
            _add_stats(srow, at_p if s == "all" else at_p[at_p["scenario"] == s])
            out["scenarios"].append(srow)
        ins = t["installs"].reset_index()
        ins.insert(0, "point", p)
        out["installs"].append(ins)
        f = t["failures"]
        n_scen = o["episodes"].to_dict()
        for cause, r in f.iterrows():
            for s in [c for c in f.columns if c != "message"]:
                if r[s]:
                    out["failures"].append({"point": p, "scenario": s, "failure": cause, "count": int(r[s]),
                                            "pct_of_episodes": 100.0 * r[s] / n_scen[s], "message": r["message"]})
        if "truss" in t:
            out["truss"].append({"point": p, **t["truss"].iloc[0].to_dict()})
    return out


def _add_stats(row: dict, g: pd.DataFrame) -> None:
    """Add to a summary row the failure probability and the workload intervals of its episodes.

    The means themselves are the summary's (:func:`asal_batch.study.summary.summary_tables`),
    so that the report and ``summary.md`` print the same numbers.
    """
    for k, v in episode_stats(g).items():
        row.setdefault(k, v)


def _margin_table(run: RunData, errs: pd.DataFrame) -> pd.DataFrame:
    """Capture-margin consumption per point, scenario (``all`` included) and axis."""
    margin_rows = []
    for p in run.points:
        e = errs[errs["point"] == p]
        for s in ordered_scenarios(e["scenario"]) + ["all"]:
            g = e if s == "all" else e[e["scenario"] == s]
            if not len(g):
                continue
            for a in AXES:
                m = run.margin(p, a)
                q = float(np.percentile(g[a], CAPTURE_PERCENTILE))
                margin_rows.append({
                    "point": p, "scenario": s, "axis": a, "captures": len(g), "margin_in": m,
                    "paper_margin_in": PAPER_MARGIN_IN[a], "mean_abs_err_in": float(g[a].mean()),
                    "p997_abs_err_in": q, "max_abs_err_in": float(g[a].max()), "p997_over_margin": q / m,
                    "beyond_margin_pct": 100.0 * float((g[a] > m).mean())})
    return with_factors(run, pd.DataFrame(margin_rows, columns=_MARGIN_COLUMNS))


# Markdown views: fewer columns than the CSVs, in the order a reader scans them.
_PCT: dict[str, int | str] = {"success_pct": 1, "ci_low_pct": 1, "ci_high_pct": 1, "pct_of_episodes": 1,
                              "beyond_margin_pct": 2}


def table_views(run: RunData, t: dict[str, pd.DataFrame]) -> dict[str, tuple[pd.DataFrame, dict]]:
    """The Markdown view of each table: the columns a reader scans, with their digits.

    Args:
        run: From :func:`~asal_batch.study.report.data.load_run`.
        t: :func:`report_tables` of the run.

    Returns:
        Table name -> ``(view, digits)`` for :func:`asal_batch.tables.markdown_table`.
    """
    f = run.factors
    views = {}
    # Factor values span orders of magnitude (metres of sigma, inches of margin).
    pct = {**_PCT, **{name: ".4g" for name in f}}
    p = t["success_by_point"]
    views["success_by_point"] = (_with_rates(p, ["point", *f, "installs", "episodes", "failures", "success_pct",
                                                 "ci_low_pct", "ci_high_pct"], workload=True), pct)
    s = t["success_by_scenario"]
    views["success_by_scenario"] = (_with_rates(s, ["point", *f, "scenario", "installs", "episodes", "failures",
                                                    "success_pct", "ci_low_pct", "ci_high_pct"]), pct)
    ins = t["installs"]
    weak = ins[ins["successes"] < ins["episodes"]].sort_values(["success_pct", "episodes"], ascending=[True, False],
                                                            kind="stable").head(N_WEAKEST)
    views["installs"] = (weak[["point", *f, "install", "scenario", "episodes", "successes", "success_pct",
                               "ci_low_pct", "ci_high_pct", "interventions_per_episode"]], pct)
    fl = t["failures"]
    if len(fl):
        # Episodes per cause in each scenario and in all, one row per point and cause.
        wide = fl.pivot_table(index=["point", "failure"], columns="scenario", values="count", aggfunc="sum",
                              fill_value=0)
        wide = wide[[c for c in ordered_scenarios(wide.columns) if c != "all"] + ["all"]].reset_index()
        wide.columns.name = None
        share = fl[fl["scenario"] == "all"].set_index(["point", "failure"])
        wide["pct_of_episodes"] = [share.loc[(a, b), "pct_of_episodes"] for a, b in zip(wide["point"], wide["failure"])]
        wide["message"] = [share.loc[(a, b), "message"] for a, b in zip(wide["point"], wide["failure"])]
        wide = with_factors(run, wide).sort_values(["point", "all"], ascending=[True, False], kind="stable")
        views["failures"] = (wide, pct)
    else:
        views["failures"] = (fl, pct)
    views["interventions"] = (t["interventions"], pct)
    views["robot_time"] = (t["robot_time"], {**pct, "robot_time_mean_s": 1, "robot_time_p95_s": 1,
                                             "approach_steps_mean": 2, "search_steps_mean": 2})
    m = t["capture_margins"]
    if len(m):
        wide = m.pivot_table(index=["point", "scenario"], columns="axis",
                             values=["p997_abs_err_in", "margin_in", "p997_over_margin"], sort=False)
        wide.columns = [f"{a} {v.replace('_abs_err_in', ' |err| [in]').replace('_over_margin', '/margin')}"
                        .replace("margin_in", "margin [in]") for v, a in wide.columns]
        order = [c for a in AXES for c in (f"{a} p997 |err| [in]", f"{a} margin [in]", f"{a} p997/margin")]
        wide = wide[order].reset_index()
        caps = m[m["axis"] == "x"].set_index(["point", "scenario"])["captures"]
        wide.insert(2, "captures", [int(caps.loc[(a, b)]) for a, b in zip(wide["point"], wide["scenario"])])
        views["capture_margins"] = (wide, pct)
    else:
        views["capture_margins"] = (m, {})
    if "truss" in t:
        tr = t["truss"].copy()
        for c in ("p_all", "ci_low", "ci_high"):
            tr[c + "_pct"] = 100.0 * tr[c]
        views["truss"] = (tr[["point", *f, "episodes_per_install_min", "p_all_pct", "ci_low_pct", "ci_high_pct",
                              "interventions_per_truss", "robot_time_per_truss_h"]],
                          {**pct, "p_all_pct": 1, "ci_low_pct": 1, "ci_high_pct": 1, "robot_time_per_truss_h": 2})
    views["paper_comparison"] = (t["paper_comparison"], {})
    if "sensitivity" in t:
        views["sensitivity"] = (t["sensitivity"], {"S1": 3, "S1_raw": 3, "S1_chance95": 3, "p_value": 3, "SRC": 3, "SRC2": 3,
                                                   "R2": 3})
    if "sobol" in t:
        so = t["sobol"]
        views["sobol"] = (pd.DataFrame({"output": so["output"], "factor": so["factor"],
                                        "S1 ± 95 %": _pm(so["S1"], so["S1_conf"]),
                                        "ST ± 95 %": _pm(so["ST"], so["ST_conf"]),
                                        "noise_share": so["noise_share"], "note": so["note"]}), {"noise_share": 3})
        s2 = t["sobol_second_order"]
        views["sobol_second_order"] = (pd.DataFrame({"output": s2["output"], "factor_1": s2["factor_1"],
                                                     "factor_2": s2["factor_2"],
                                                     "S2 ± 95 %": _pm(s2["S2"], s2["S2_conf"])}), {})
    if "episode_drivers" in t:
        d = t["episode_drivers"]
        # The dummy is the yardstick: it stays in the view wherever it ranks.
        shown = d[(d["rank"] <= N_DRIVERS) | (d["input"] == salib.DUMMY)]
        views["episode_drivers"] = (pd.DataFrame({
            "rank": shown["rank"], "input": shown["input"], "ranked_by": shown["ranked_by"],
            "index ± 95 %": _pm(shown["index"], shown["index_conf"]), "above_dummy": shown["above_dummy"],
            "S1 ± 95 %": _pm(shown["S1"], shown["S1_conf"]),
            "rbd_fast_S1 ± 95 %": _pm(shown["rbd_fast_S1"], shown["rbd_fast_S1_conf"]),
            "pawn_median": shown["pawn_median"]}), {"pawn_median": 3})
    return views


#: Markdown column of P(failure) with its interval.
P_FAIL_COLUMN = "P(failure) [95 % CP]"
#: Markdown columns of the workload with their intervals.
INTERVENTIONS_COLUMN = "interventions / episode [95 %]"
ROBOT_TIME_COLUMN = "robot time / episode [s] [95 %]"


def _with_rates(t: pd.DataFrame, columns: list[str], workload: bool = False) -> pd.DataFrame:
    """``t[columns]`` with P(failure) and, if asked, the workload, each as ``value [low, high]`` text.

    Failure probabilities of a few in 10,000 vanish at a percentage's digits, so
    they get significant digits; a point without failures reads ``0 [0, hi]``, hi
    being the exact two-sided bound.
    """
    v = t[columns].copy()
    v[P_FAIL_COLUMN] = [f"{_sig(p)} [{_sig(lo)}, {_sig(hi)}]" for p, lo, hi in
                        zip(t["p_fail"], t["p_fail_ci_low"], t["p_fail_ci_high"])]
    if workload:
        v[INTERVENTIONS_COLUMN] = [f"{m:.3g} [{lo:.3g}, {hi:.3g}]" for m, lo, hi in
                                   zip(t["interventions_per_episode"], t["interventions_ci_low"],
                                       t["interventions_ci_high"])]
        v[ROBOT_TIME_COLUMN] = [f"{m:.1f} [{lo:.1f}, {hi:.1f}]" for m, lo, hi in
                                zip(t["robot_time_mean_s"], t["robot_time_ci_low_s"], t["robot_time_ci_high_s"])]
    return v


def _sig(x: float) -> str:
    """A probability to two significant digits (``"0"`` for exactly 0, ``"n/a"`` for NaN)."""
    if not math.isfinite(x):
        return "n/a"
    return "0" if x == 0 else f"{x:.2g}"


def _pm(value, conf) -> list[str]:
    """``"0.412 ± 0.031"`` per row (``"n/a"`` where the index is undefined)."""
    return [f"{v:.3f} ± {c:.3f}" if math.isfinite(v) and math.isfinite(c) else "n/a"
            for v, c in zip(np.asarray(value, float), np.asarray(conf, float))]
