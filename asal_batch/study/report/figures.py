"""The figures of a study report, drawn on :class:`matplotlib.figure.Figure` objects.

A Figure renders through the Agg canvas without pyplot, so the report changes no
global matplotlib state and needs no display. :func:`report_figures` lists the
figures a run gets: for each swept factor, P(failure) per episode on a log axis
(exact intervals, bounds where nothing failed) beside the workload (interventions
and robot time per episode); heatmaps of two-factor grids (P(failure) on a log
colour scale, and the workload); success per scenario, capture errors against the
capture zones, the whole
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
    episode_stats,
    factor_label,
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
            figs.append(("success_by_point", f"failure_workload_vs_{f}",
                         lambda p, f=f: _fig_factor(run, points, f, p)))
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


def failure_plot_values(t: pd.DataFrame) -> pd.DataFrame:
    """What a log axis of P(failure) draws for each row: a point with its interval, or a bound.

    A row without failures has no point on a log axis (log 0 is not on it), and
    dropping it would hide the best conditions: it is drawn as its one-sided 95 %
    upper bound instead (``1 - 0.05^(1/n)``, about 3/n), marked as a bound.

    Args:
        t: Rows with ``failures``, ``p_fail``, ``p_fail_ci_low``, ``p_fail_ci_high``
            and ``p_fail_upper`` (:func:`~asal_batch.study.report.data.failure_probability`).

    Returns:
        Per row (same index): ``y`` (P(failure), NaN without failures), ``err_low``
        and ``err_high`` (the 95 % Clopper-Pearson interval as distances below and
        above ``y``, NaN without failures) and ``bound`` (the one-sided upper bound
        where there are no failures, else NaN). Every finite ``y`` and ``bound`` is
        above 0.
    """
    zero = t["failures"].to_numpy(int) == 0
    p = t["p_fail"].to_numpy(float)
    y = np.where(zero, np.nan, p)
    return pd.DataFrame({"y": y, "err_low": y - np.where(zero, np.nan, t["p_fail_ci_low"].to_numpy(float)),
                         "err_high": np.where(zero, np.nan, t["p_fail_ci_high"].to_numpy(float)) - y,
                         "bound": np.where(zero, t["p_fail_upper"].to_numpy(float), np.nan)}, index=t.index)


#: Workload panels beside P(failure): column, interval columns, axis label.
_WORKLOAD = (("interventions_per_episode", "interventions_ci_low", "interventions_ci_high",
              "operator interventions per episode\n(mean, 95 % interval)"),
             ("robot_time_mean_s", "robot_time_ci_low_s", "robot_time_ci_high_s",
              "robot time per episode [s]\n(mean, 95 % interval)"))
_P_FAIL_LABEL = "P(failure) per episode\n(95 % Clopper-Pearson interval)"
_BOUND_LABEL = "no failure: one-sided 95 % upper bound"


def _pooled(run: RunData, points: pd.DataFrame, mask) -> dict:
    """:func:`episode_stats` of the episodes of the points where ``mask`` holds."""
    ids = set(points.loc[mask, "point"].astype(int))
    return episode_stats(run.df[run.df["point"].isin(ids)])


def _factor_series(run: RunData, points: pd.DataFrame, factor: str) -> tuple[str, list[tuple[str, pd.DataFrame]]]:
    """The series of a per-factor figure: ``(subtitle, [(label, rows), ...])``.

    Each rows frame holds ``factor`` and the rates and workload of
    :func:`episode_stats`: the points themselves (sampled sweeps, or one series
    per combination of the other grid factors), or the points pooled per level
    of ``factor`` when a grid has more combinations than :data:`MAX_SERIES`.
    """
    others = [f for f in run.factors if f != factor]
    if run.method != "grid":
        return "each point", [("", points)]
    if not others:
        return "", [("", points)]
    keys = points[others].astype(str).agg(", ".join, axis=1)
    if keys.nunique() <= MAX_SERIES:
        return "one series per value of the other factors", [
            (", ".join(f"{o}={fmt_value(v)}" for o, v in zip(others, g[others].iloc[0])), g)
            for _, g in points.groupby(keys, sort=False)]
    levels = _factor_order(run, factor, points[factor])
    pooled = pd.DataFrame([{factor: v, **_pooled(run, points, points[factor] == v)} for v in levels])
    return "pooled over the other factors", [("", pooled)]


def _fig_factor(run: RunData, points: pd.DataFrame, factor: str, path: Path):
    """P(failure) on a log axis, interventions and robot time per episode against one factor."""
    fig = _figure(13.5, 4.4)
    ax_p, *ax_w = fig.subplots(1, 3)
    title, groups = _factor_series(run, points, factor)
    numeric = sens.is_numeric(points[factor])
    levels = _factor_order(run, factor, points[factor])
    sampled = run.method != "grid"
    # Series that coincide (every point at 0 failures, say) would hide each other:
    # each gets its own marker and a small sideways shift.
    span = float(np.ptp(points[factor].astype(float))) if numeric else 1.0
    if len(groups) > 1 and span > 0:
        title += "; series shifted slightly along x"
    style = dict(capsize=2 if sampled else 3, markersize=3 if sampled else 5, elinewidth=0.6 if sampled else 1.0,
                 alpha=0.75 if sampled else 1.0)
    bounds_drawn = False
    ends: list[float] = []
    for k, (label, g) in enumerate(groups):
        shift = (k - (len(groups) - 1) / 2) * (0.012 * span if numeric else 0.6 / len(groups)) \
            if len(groups) > 1 else 0.0
        order = g[factor].astype(float).argsort(kind="stable") if numeric else \
            g[factor].map({v: i for i, v in enumerate(levels)}).argsort(kind="stable")
        g = g.iloc[np.asarray(order)]
        x = (g[factor].astype(float).to_numpy() if numeric else
             np.array([levels.index(v) for v in g[factor]], float)) + shift
        color, marker = f"C{k % 10}", "osD^<>PX*"[k % 9]
        line = "-" if not sampled else "none"
        v = failure_plot_values(g)
        # NaN (no failure) breaks the line: a line through a bound would read as a measurement.
        ax_p.errorbar(x, v["y"], yerr=np.vstack([v["err_low"], v["err_high"]]), color=color, marker=marker,
                      linestyle=line, label=label or None, **style)
        b = v["bound"].to_numpy(float)
        has_b = np.isfinite(b)
        if has_b.any():
            bounds_drawn = True
            ax_p.plot(x[has_b], b[has_b], linestyle="none", marker="v", markersize=style["markersize"] + 2,
                      markerfacecolor="white", color=color, alpha=style["alpha"])
            for xi, bi in zip(x[has_b], b[has_b]):
                ax_p.plot([xi, xi], [bi, bi / 4], linestyle=":", color=color, linewidth=0.9, alpha=style["alpha"])
            ends += list(b[has_b] / 4) + list(b[has_b])
        ends += list((v["y"] - v["err_low"]).dropna()) + list((v["y"] + v["err_high"]).dropna())
        for ax, (col, lo, hi, _) in zip(ax_w, _WORKLOAD):
            m = g[col].to_numpy(float)
            ax.errorbar(x, m, yerr=np.vstack([m - g[lo].to_numpy(float), g[hi].to_numpy(float) - m]), color=color,
                        marker=marker, linestyle=line, **style)
    ax_p.set_yscale("log")
    pos = [e for e in ends if math.isfinite(e) and e > 0]
    if pos:
        ax_p.set_ylim(min(pos) / 2, min(1.6, max(pos) * 2))
    if bounds_drawn:
        from matplotlib.lines import Line2D

        handles, labels = ax_p.get_legend_handles_labels()
        handles.append(Line2D([], [], linestyle=":", marker="v", markerfacecolor="white", color="0.3"))
        labels.append(_BOUND_LABEL)
        ax_p.legend(handles, labels, fontsize=7, loc="best")
    elif any(label for label, _ in groups):
        ax_p.legend(fontsize=7, loc="best")
    ax_p.set_ylabel(_P_FAIL_LABEL)
    for ax, (*_, ylabel) in zip(ax_w, _WORKLOAD):
        ax.set_ylabel(ylabel)
    # Counts start at 0 (none is the laboratory's ideal); robot time keeps its own
    # range, where a factor's seconds would be squashed by the zero.
    ax_w[0].set_ylim(bottom=0.0)
    for ax in (ax_p, *ax_w):
        if not numeric:
            ax.set_xticks(range(len(levels)), [fmt_value(v) for v in levels])
        ax.set_xlabel(factor_label(factor))
        ax.grid(alpha=0.3, which="both" if ax is ax_p else "major")
    fig.suptitle(f"{run.name}: failure probability and workload vs {factor}" + (f" ({title})" if title else ""),
                 fontsize=10)
    fig.savefig(path)
    return fig


def _text_color(cmap, norm, value) -> str:
    """Black or white, whichever reads on the cell colour of ``value``."""
    r, g, b, _ = cmap(norm(value))
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def heatmap_cells(run: RunData, points: pd.DataFrame, f1: str, f2: str) -> tuple[list, list, list[list[dict]]]:
    """The cells of a two-factor heatmap: ``(rows, cols, stats)``.

    Args:
        run: From :func:`~asal_batch.study.report.data.load_run`.
        points: The report's ``success_by_point`` table.
        f1: Factor of the rows.
        f2: Factor of the columns.

    Returns:
        The levels of ``f1`` and ``f2`` in file order, and per cell the
        :func:`~asal_batch.study.report.data.episode_stats` of its episodes pooled
        over the other factors (``None`` for a combination that did not run).
    """
    rows = _factor_order(run, f1, points[f1])
    cols = _factor_order(run, f2, points[f2])
    cells = [[None for _ in cols] for _ in rows]
    for i, a in enumerate(rows):
        for j, b in enumerate(cols):
            mask = (points[f1] == a) & (points[f2] == b)
            if mask.any():
                cells[i][j] = _pooled(run, points, mask)
    return rows, cols, cells


def _fig_heatmap(run: RunData, points: pd.DataFrame, f1: str, f2: str, path: Path):
    """Heatmaps of a factor pair: P(failure) on a log colour scale, interventions and robot time."""
    from matplotlib.colors import LogNorm, Normalize

    rows, cols, cells = heatmap_cells(run, points, f1, f2)
    fig = _figure(3 * (1.6 + 1.15 * len(cols)), 1.7 + 0.75 * len(rows))
    axes = fig.subplots(1, 3)
    stat = lambda key: np.array([[c[key] if c else np.nan for c in r] for r in cells], float)  # noqa: E731
    p, lo, hi, k, upper = (stat(c) for c in ("p_fail", "p_fail_ci_low", "p_fail_ci_high", "failures", "p_fail_upper"))
    n = stat("episodes")
    failed = np.isfinite(p) & (k > 0)
    # On a log scale a zero has no colour: zero-failure cells are hatched grey and
    # state their bound instead; the colour range spans the measured rates and the bounds.
    span = np.r_[p[failed], upper[np.isfinite(upper) & ~failed]]
    vmin, vmax = (float(span.min()), float(span.max())) if span.size else (1e-4, 1.0)
    if vmax <= vmin * 1.0001:
        vmin, vmax = vmin / 3, min(1.0, vmax * 3)
    norm = LogNorm(vmin=vmin, vmax=vmax)
    cmap = _cmap("RdYlGn_r")
    ax = axes[0]
    im = ax.imshow(np.ma.masked_where(~failed, np.where(failed, p, 1.0)), cmap=cmap, norm=norm, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(cols)):
            if not np.isfinite(p[i, j]):
                continue
            if failed[i, j]:
                ax.text(j, i, f"{p[i, j]:.2g}\n[{lo[i, j]:.2g}, {hi[i, j]:.2g}]", ha="center", va="center",
                        fontsize=7, color=_text_color(cmap, norm, p[i, j]))
            else:
                ax.add_patch(_hatched_cell(i, j))
                ax.text(j, i, f"0 of {int(n[i, j])}\n< {upper[i, j]:.2g}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, label="P(failure) per episode (log scale)")
    ax.set_title("P(failure), 95 % Clopper-Pearson\n(hatched: no failure, one-sided 95 % bound)", fontsize=8)
    for ax, (col, c_lo, c_hi, label) in zip(axes[1:], _WORKLOAD):
        m, mlo, mhi = stat(col), stat(c_lo), stat(c_hi)
        finite = m[np.isfinite(m)]
        w_lo, w_hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if w_hi <= w_lo:  # one value everywhere: a range about it, so that the colour bar is readable
            w_lo, w_hi = (w_lo * 0.9, w_lo * 1.1) if w_lo > 0 else (0.0, 1.0)
        wnorm = Normalize(vmin=w_lo, vmax=w_hi)
        wmap = _cmap("viridis")
        im = ax.imshow(m, cmap=wmap, norm=wnorm, aspect="auto")
        fmt = ".1f" if col == "robot_time_mean_s" else ".3g"
        for i in range(len(rows)):
            for j in range(len(cols)):
                if np.isfinite(m[i, j]):
                    ax.text(j, i, f"{m[i, j]:{fmt}}\n[{mlo[i, j]:{fmt}}, {mhi[i, j]:{fmt}}]", ha="center",
                            va="center", fontsize=7, color=_text_color(wmap, wnorm, m[i, j]))
        fig.colorbar(im, ax=ax, label=label.split("\n")[0])
        ax.set_title(label.replace("\n", " "), fontsize=8)
    for ax in axes:
        ax.set_xticks(range(len(cols)), [fmt_value(v) for v in cols])
        ax.set_yticks(range(len(rows)), [fmt_value(v) for v in rows])
        ax.set_xlabel(factor_label(f2))
        ax.set_ylabel(factor_label(f1))
    others = [f for f in run.factors if f not in (f1, f2)]
    fig.suptitle(f"{run.name}: failure probability and workload per {f1} x {f2}"
                 + (" (pooled over " + ", ".join(others) + ")" if others else ""), fontsize=10)
    fig.savefig(path)
    return fig


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def _hatched_cell(i: int, j: int):
    from matplotlib.patches import Rectangle

    return Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.9", edgecolor="0.6", hatch="//", linewidth=0)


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
