"""The figures of a study report, drawn on :class:`matplotlib.figure.Figure` objects.

A Figure renders through the Agg canvas without pyplot, so the report changes no
global matplotlib state and needs no display. :func:`report_figures` lists the
figures a run gets: success against each swept factor, heatmaps of two-factor
grids, success per scenario, capture errors against the capture zones, the whole
truss, the sensitivity indices (binned, or SALib's Sobol' indices of a Saltelli
design) and the drawn inputs that drive the episode outcome.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Callable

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
    fmt_value,
    ordered_scenarios,
    point_label,
    pooled_success,
)
from asal_batch.study.report.tables import N_DRIVERS
from asal_batch.study.summary import TRUSS_INSTALLS

#: Most series (or bars per group) in one figure before the points are pooled instead.
MAX_SERIES = 8
#: Most factor pairs drawn as heatmaps (a grid of k factors has k(k-1)/2 pairs).
MAX_HEATMAPS = 10
#: Most outputs drawn in the sensitivity chart (the table has them all).
MAX_SENSITIVITY_PANELS = 6
#: Range of the Sobol' index axis: indices belong to [0, 1], their intervals may run past it.
SOBOL_YLIM = (-0.5, 1.5)


def report_figures(run: RunData, tables: dict[str, pd.DataFrame]) -> list[tuple[str, str, Callable]]:
    """The figures of a run's report, in the order report.md shows them.

    Args:
        run: From :func:`~asal_batch.study.report.data.load_run`.
        tables: :func:`~asal_batch.study.report.tables.report_tables` of the run.

    Returns:
        ``(section, stem, draw)`` per figure: the table it is shown under, its file
        name without the extension, and a function drawing it to the path it is
        given (returning False when there was nothing to draw).
    """
    figs: list[tuple[str, str, Callable]] = []
    points = tables["success_by_point"]
    if run.factors and len(points) > 1:
        for f in run.factors:
            figs.append(("success_by_point", f"success_vs_{f}",
                         lambda p, f=f: _fig_success_vs_factor(run, points, f, p)))
        if run.method == "grid":
            for f1, f2 in list(itertools.combinations(run.factors, 2))[:MAX_HEATMAPS]:
                figs.append(("success_by_point", f"heatmap_{f1}__{f2}",
                             lambda p, a=f1, b=f2: _fig_heatmap(run, points, a, b, p)))
    figs.append(("success_by_scenario", "success_by_scenario",
                 lambda p: _fig_scenarios(run, tables["success_by_scenario"], p)))
    errs = capture_errors(run.df)
    if len(errs):
        figs.append(("capture_margins", "capture_margin", lambda p: _fig_capture(run, errs, p)))
        figs.append(("capture_margins", "capture_consumption", lambda p: _fig_consumption(run, errs, p)))
    if "truss" in tables:
        figs.append(("truss", "truss_success", lambda p: _fig_truss(run, tables["truss"], p)))
    if "sensitivity" in tables:
        figs.append(("sensitivity", "sensitivity", lambda p: _fig_sensitivity(tables["sensitivity"], p)))
    if "sobol" in tables:
        figs.append(("sobol", "sobol_indices", lambda p: _fig_sobol(tables["sobol"], p)))
    if "episode_drivers" in tables:
        figs.append(("episode_drivers", "episode_drivers", lambda p: _fig_drivers(tables["episode_drivers"], p)))
    return figs



def _figure(width: float = 6.4, height: float = 4.2):
    # Imported here: matplotlib is needed only when a report draws its figures.
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _errorbars(rate_pct, lo_pct, hi_pct):
    rate, lo, hi = (np.asarray(v, float) for v in (rate_pct, lo_pct, hi_pct))
    return np.vstack([rate - lo, hi - rate])


def _factor_order(run: RunData, factor: str, values) -> list:
    if factor in run.levels:
        return [v for v in run.levels[factor] if v in set(values)]
    return sorted(set(values), key=lambda v: (str(type(v)), v))


def _fig_success_vs_factor(run: RunData, points: pd.DataFrame, factor: str, path: Path) -> None:
    fig = _figure()
    ax = fig.add_subplot()
    others = [f for f in run.factors if f != factor]
    numeric = sens.is_numeric(points[factor])
    if run.method != "grid" or not others:
        groups = [("", points)]
        title = "each point" if run.method != "grid" else ""
    else:
        keys = points[others].astype(str).agg(", ".join, axis=1)
        n_groups = keys.nunique()
        if n_groups <= MAX_SERIES:
            groups = [(", ".join(f"{o}={fmt_value(v)}" for o, v in zip(others, g[others].iloc[0])), g)
                      for _, g in points.groupby(keys, sort=False)]
            title = "one series per value of the other factors"
        else:
            groups = [("pooled over the other factors", points)]
            title = "pooled over the other factors"
    levels = _factor_order(run, factor, points[factor])
    # Series that coincide (every point at 100 %, say) would hide each other: give
    # each its own marker and, on a numeric axis, a small sideways shift.
    span = float(np.ptp(points[factor].astype(float))) if numeric else 0.0
    if numeric and len(groups) > 1 and span > 0:
        title += "; series shifted slightly along x"
    for k, (label, g) in enumerate(groups):
        shift = (k - (len(groups) - 1) / 2) * 0.012 * span if len(groups) > 1 else 0.0
        if run.method == "grid" and len(groups) == 1 and others:
            g = pd.DataFrame([{factor: v, **pooled_success(g[g[factor] == v])} for v in levels])
        g = g.sort_values(factor, key=(None if numeric else lambda s: s.map({v: i for i, v in enumerate(levels)})))
        yerr = _errorbars(g["success_pct"], g["ci_low_pct"], g["ci_high_pct"])
        if numeric:
            ax.errorbar(g[factor].astype(float) + shift, g["success_pct"], yerr=yerr, capsize=3,
                        marker="osD^vPX*"[k % 8],
                        linestyle="-" if run.method == "grid" else "none", label=label or None)
        else:
            width = 0.8 / len(groups)
            x = np.array([levels.index(v) for v in g[factor]]) - 0.4 + width * (k + 0.5)
            ax.bar(x, g["success_pct"], width=width, yerr=yerr, capsize=3, label=label or None)
    if not numeric:
        ax.set_xticks(range(len(levels)), [fmt_value(v) for v in levels])
    ax.set_xlabel(factor)
    ax.set_ylabel("success [%] (95 % Wilson interval)")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 105)
    ax.set_title(f"{run.name}: success vs {factor}" + (f"\n({title})" if title else ""), fontsize=10)
    if any(label for label, _ in groups):
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.savefig(path)


def _fig_heatmap(run: RunData, points: pd.DataFrame, f1: str, f2: str, path: Path) -> None:
    rows = _factor_order(run, f1, points[f1])
    cols = _factor_order(run, f2, points[f2])
    rate = np.full((len(rows), len(cols)), np.nan)
    text = [["" for _ in cols] for _ in rows]
    for i, a in enumerate(rows):
        for j, b in enumerate(cols):
            g = points[(points[f1] == a) & (points[f2] == b)]
            if len(g):
                r = pooled_success(g)
                rate[i, j] = r["success_pct"]
                text[i][j] = f"{r['success_pct']:.1f}\n[{r['ci_low_pct']:.0f}, {r['ci_high_pct']:.0f}]"
    fig = _figure(1.6 + 1.1 * len(cols), 1.4 + 0.7 * len(rows))
    ax = fig.add_subplot()
    im = ax.imshow(rate, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(cols)):
            ax.text(j, i, text[i][j], ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(cols)), [fmt_value(v) for v in cols])
    ax.set_yticks(range(len(rows)), [fmt_value(v) for v in rows])
    ax.set_xlabel(f2)
    ax.set_ylabel(f1)
    others = [f for f in run.factors if f not in (f1, f2)]
    ax.set_title(f"{run.name}: success [%] and 95 % interval" + ("\n(pooled over " + ", ".join(others) + ")" if others else ""),
                 fontsize=9)
    fig.colorbar(im, ax=ax, label="success [%]")
    fig.savefig(path)


def _survival(ax, values, label, **kw) -> None:
    v = np.sort(np.asarray(values, float))
    if not v.size:
        return
    # P(|e| > t) at each observed value: the tail the margin must cover, on a log axis.
    surv = 1.0 - np.arange(1, v.size + 1) / v.size
    ax.step(v, np.maximum(surv, 0.5 / v.size), where="post", label=f"{label} (n={v.size})", **kw)


def _fig_capture(run: RunData, errs: pd.DataFrame, path: Path) -> None:
    fig = _figure(12, 3.8)
    axes = fig.subplots(1, 3)
    scen = ordered_scenarios(errs["scenario"])
    for ax, a in zip(axes, AXES):
        for s in scen:
            _survival(ax, errs.loc[errs["scenario"] == s, a], s)
        ax.axvline(PAPER_MARGIN_IN[a], color="k", linestyle="--", label=f"paper zone +/-{PAPER_MARGIN_IN[a]:g} in")
        swept = sorted({run.margin(p, a) for p in run.points} - {PAPER_MARGIN_IN[a]})
        for k, m in enumerate(swept):
            ax.axvline(m, color="0.5", linestyle=":", label="run's margins" if k == 0 else None)
        ax.axhline(1 - CAPTURE_PERCENTILE / 100, color="r", linewidth=0.8, label="0.3 % tail (99.7th pct)")
        ax.set_yscale("log")
        ax.set_xlabel(f"|capture error {a.upper()}| [in]")
        ax.set_ylabel("fraction of captures beyond")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.suptitle(f"{run.name}: capture errors against the capture zones (paper §3), all points", fontsize=10)
    fig.savefig(path)


def _fig_consumption(run: RunData, errs: pd.DataFrame, path: Path) -> None:
    fig = _figure(12, 3.8)
    axes = fig.subplots(1, 3)
    scen = ordered_scenarios(errs["scenario"])
    for ax, a in zip(axes, AXES):
        m = np.array([run.margin(int(p), a) for p in errs["point"]])
        ratio = errs[a].to_numpy(float) / m if len(errs) else np.empty(0)
        for s in scen:
            _survival(ax, ratio[(errs["scenario"] == s).to_numpy()], s)
        ax.axvline(1.0, color="k", linestyle="--", label="the point's margin")
        ax.axhline(1 - CAPTURE_PERCENTILE / 100, color="r", linewidth=0.8, label="0.3 % tail (99.7th pct)")
        ax.set_yscale("log")
        ax.set_xlabel(f"|capture error {a.upper()}| / margin")
        ax.set_ylabel("fraction of captures beyond")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.suptitle(f"{run.name}: share of the capture zone used, each capture against its point's margin",
                 fontsize=10)
    fig.savefig(path)


def _fig_scenarios(run: RunData, scen: pd.DataFrame, path: Path) -> None:
    order = ordered_scenarios(scen["scenario"][scen["scenario"] != "all"]) + ["all"]
    pts = list(run.points)
    pooled = len(pts) > MAX_SERIES
    fig = _figure(max(6.4, 1.2 * len(order) + 0.3 * len(pts)), 4.2)
    ax = fig.add_subplot()
    groups = [("all points pooled", scen)] if pooled else [(point_label(run, p), scen[scen["point"] == p])
                                                           for p in pts]
    width = 0.8 / len(groups)
    for k, (label, g) in enumerate(groups):
        r = pd.DataFrame([{"scenario": s, **pooled_success(g[g["scenario"] == s])} for s in order])
        x = np.arange(len(order)) - 0.4 + width * (k + 0.5)
        ax.bar(x, r["success_pct"], width=width, label=label if len(groups) > 1 or pooled else None,
               yerr=_errorbars(r["success_pct"], r["ci_low_pct"], r["ci_high_pct"]), capsize=2)
    ax.set_xticks(range(len(order)), order)
    ax.set_ylabel("success [%] (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{run.name}: success per scenario (paper §2, §5.2)", fontsize=10)
    if len(groups) > 1 or pooled:
        ax.legend(fontsize=6, loc="lower left")
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path)


def _fig_truss(run: RunData, truss: pd.DataFrame, path: Path) -> None:
    fig = _figure(max(4.0, 0.6 * len(truss) + 2), 4.0)
    ax = fig.add_subplot()
    p = 100.0 * truss["p_all"].to_numpy(float)
    ax.bar(range(len(truss)), p, yerr=_errorbars(p, 100 * truss["ci_low"], 100 * truss["ci_high"]), capsize=4)
    ax.set_xticks(range(len(truss)), [str(v) for v in truss["point"]])
    ax.set_xlabel("study point")
    ax.set_ylabel(f"P(all {TRUSS_INSTALLS} installs succeed) [%]")
    ax.set_ylim(0, 105)
    ax.set_title("whole truss, Lindstrom-Madden 95 % interval", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path)


def _panel_grid(n: int):
    """A figure of ``n`` index panels, three to a row, and its axes (flat)."""
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig = _figure(4.2 * ncol, 3.4 * nrow)
    return fig, np.atleast_1d(fig.subplots(nrow, ncol)).ravel()


def _finish_panels(axes, n: int) -> None:
    """Hide the grid's unused panels; the legend goes on the first."""
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6)


def _fig_sensitivity(table: pd.DataFrame, path: Path) -> bool:
    outs = [o for o in table["output"].unique() if table.loc[table["output"] == o, "S1"].notna().any()]
    outs = outs[:MAX_SENSITIVITY_PANELS]
    if not outs:
        return False
    fig, axes = _panel_grid(len(outs))
    for ax, out in zip(axes, outs):
        g = table[table["output"] == out]
        x = np.arange(len(g))
        ax.bar(x - 0.2, g["S1"].fillna(0), width=0.4, label="S1 (binned, bias-corrected)")
        ax.bar(x + 0.2, g["SRC2"].fillna(0), width=0.4, label="SRC^2 (linear)")
        ax.scatter(x - 0.2, g["S1_chance95"], marker="_", s=300, color="k", label="chance level (95 %)", zorder=3)
        ax.set_xticks(x, g["factor"], rotation=20, ha="right", fontsize=7)
        ax.set_ylim(0, 1.05)
        r2 = g["R2"].iloc[0]
        ax.set_title(f"{out}" + (f" (R^2 {r2:.2f})" if math.isfinite(r2) else ""), fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    _finish_panels(axes, len(outs))
    fig.suptitle("first-order sensitivity indices from the study points", fontsize=10)
    fig.savefig(path)
    return True


def _fig_sobol(table: pd.DataFrame, path: Path) -> bool:
    def drawn(g):
        # SALib returns zeros where its A and B rows are constant (the note says so): nothing to draw.
        v = g[["S1", "ST", "S1_conf", "ST_conf"]].to_numpy(float)
        return np.isfinite(v).any() and np.nanmax(np.abs(v)) > 0

    outs = [o for o, g in table.groupby("output", sort=False) if drawn(g)][:MAX_SENSITIVITY_PANELS]
    if not outs:
        return False
    fig, axes = _panel_grid(len(outs))
    for ax, out in zip(axes, outs):
        g = table[table["output"] == out]
        x = np.arange(len(g))
        ax.bar(x - 0.2, g["S1"], width=0.4, yerr=g["S1_conf"], capsize=3, label="S1 (first order)")
        ax.bar(x + 0.2, g["ST"], width=0.4, yerr=g["ST_conf"], capsize=3, label="ST (total)")
        share = g["noise_share"].iloc[0]
        if math.isfinite(share):
            ax.axhline(share, color="k", linestyle="--", linewidth=0.8, label="episode noise share")
        ax.axhline(0.0, color="0.3", linewidth=0.6)
        ax.set_xticks(x, g["factor"], rotation=20, ha="right", fontsize=7)
        # Indices live in [0, 1]; a few base samples scatter them (and their intervals)
        # far beyond, which would squash the readable ones: the axis is clipped.
        lo, hi = SOBOL_YLIM
        ends = np.r_[g["S1"] - g["S1_conf"], g["ST"] - g["ST_conf"], g["S1"] + g["S1_conf"], g["ST"] + g["ST_conf"]]
        clipped = bool(np.any(ends[np.isfinite(ends)] < lo) or np.any(ends[np.isfinite(ends)] > hi))
        ax.set_ylim(max(lo, min(-0.05, np.nanmin(ends))), min(hi, max(1.05, np.nanmax(ends))))
        ax.set_title(out + (" (axis clipped)" if clipped else ""), fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    _finish_panels(axes, len(outs))
    fig.suptitle("Sobol' indices of the Saltelli design (SALib), 95 % bootstrap intervals", fontsize=10)
    fig.savefig(path)
    return True


def _fig_drivers(table: pd.DataFrame, path: Path) -> bool:
    dummy = table[table["input"] == salib.DUMMY]
    g = table[table["index"].notna()].head(N_DRIVERS)
    if not len(g):
        return False
    if len(dummy) and not (g["input"] == salib.DUMMY).any():
        g = pd.concat([g, dummy])
    y = np.arange(len(g))[::-1]
    fig = _figure(6.4, 1.2 + 0.28 * len(g))
    ax = fig.add_subplot()
    colors = ["0.6" if name == salib.DUMMY else "C0" for name in g["input"]]
    ax.barh(y, g["index"], xerr=g["index_conf"], color=colors, capsize=2)
    if len(dummy) and math.isfinite(float(dummy["index"].iloc[0])):
        top = float(dummy["index"].iloc[0] + dummy["index_conf"].iloc[0])
        ax.axvline(top, color="k", linestyle="--", linewidth=0.8, label="dummy's upper 95 % bound")
        ax.legend(fontsize=7, loc="lower right")
    ax.set_yticks(y, g["input"], fontsize=7)
    ax.set_xlabel(f"{g['ranked_by'].iloc[0]} of {g['output'].iloc[0]} (SALib, 95 % bootstrap interval)")
    ax.set_title("drawn inputs that drive the episode outcome (all episodes)", fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    fig.savefig(path)
    return True
