"""Write a study run's report: ``build_report`` and the ``asal-batch report`` command.

See :mod:`asal_batch.study.report` for what the report holds.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from asal_batch.study.report.data import CAPTURE_PERCENTILE, PAPER_MARGIN_IN, RunData, load_run, point_label
from asal_batch.study.report.figures import report_figures
from asal_batch.study.report.tables import N_DRIVERS, N_WEAKEST, report_tables, table_views
from asal_batch.tables import markdown_table

#: Figure formats ``--format`` accepts.
FORMATS = ("png", "svg")

#: Section titles, in the order report.md shows the tables.
_TITLES = {
    "success_by_point": "Success per study point",
    "success_by_scenario": "Success per point and scenario",
    "truss": "Whole truss",
    "failures": "Failure causes",
    "interventions": "Operator interventions per episode",
    "robot_time": "Robot time",
    "capture_margins": "Capture-margin consumption",
    "installs": "Weakest installs",
    "paper_comparison": "Comparison with the paper",
    "sensitivity": "Sensitivity indices",
    "sobol": "Sobol' indices (Saltelli design)",
    "sobol_second_order": "Second-order Sobol' indices",
    "episode_drivers": "What drives the episode outcome: the drawn inputs",
}


#: What report.md says above a table.
_EXPLAIN = {
    "success_by_point": "Success rate per study point, with P(failure) per episode and its exact 95 % "
                        "(Clopper-Pearson) interval, and the workload: operator interventions and robot time "
                        "per episode, means with 95 % intervals (Student t; for a count that is 0 in every "
                        "episode, the exact Poisson bound). At the rates of the laboratory a success "
                        "percentage near 100 hides the differences, so the figures show, against each swept "
                        "factor, P(failure) on a log axis (a point without failures as its one-sided 95 % "
                        "upper bound, a hollow downward triangle) beside the two workloads; for grids, "
                        "heatmaps of each pair of factors (P(failure) on a log colour scale, zero-failure "
                        "cells hatched with their bound, and the workloads).",
    "capture_margins": f"The {CAPTURE_PERCENTILE:g}th percentile of |capture error| (receptacle against the "
                       "finger centre when the fingers closed) per axis, against the point's capture margin "
                       f"(paper §3: X +/-{PAPER_MARGIN_IN['x']:g}, Y +/-{PAPER_MARGIN_IN['y']:g}, "
                       f"Z +/-{PAPER_MARGIN_IN['z']:g} in). A ratio near 1 means the margin is used "
                       "up by 3 captures in 1000. The figures show the fraction of captures beyond each error "
                       "(log scale): the curve crosses the red line at the 99.7th percentile.",
    "installs": f"The {N_WEAKEST} point-install pairs with the lowest success (only those that failed at least "
                "once); `tables/installs.csv` lists every install of every point.",
    "failures": "Episodes per failure cause in each scenario and in all, per point; `pct_of_episodes` is "
                "the share of the point's episodes.",
    "paper_comparison": "Each result the paper reports beside the value simulated here. Thresholds the "
                        "paper does not give are stated in the `paper` column.",
    "sensitivity": "First-order indices S1 = Var(E[Y|X_i]) / Var(Y) of point-level outputs, estimated from "
                   "the points by the binned (correlation-ratio) given-data estimator, bias-corrected for "
                   "the classes (epsilon squared); `S1_chance95` is what a factor with no effect reaches by "
                   "chance (95th percentile over random permutations of the factor against the output) and "
                   "`p_value` how often a permutation reaches the observed S1; `above_chance` is p < 0.05 "
                   "(with many output-factor pairs about one in twenty ineffective ones passes by chance). "
                   "Standardized regression coefficients (SRC, with the linear fit's R2) are the "
                   "cross-check: SRC2 near S1 with R2 near 1 means a nearly linear dependence; a large SRC2 "
                   "with a small S1 usually means too few points per class for the binned estimate. "
                   "First-order indices leave out interactions (a factor that acts only together with "
                   "another): 1 - sum of S1 is the share left to interactions and noise "
                   "(`asal_batch.study.sensitivity`).",
    "sobol": "Variance-based indices of point-level outputs from the Saltelli design of the sweep "
             "(`SALib.analyze.sobol`): S1 is the share of the output's variance over the points that a factor "
             "explains alone, ST the share it takes part in (alone and with the others); ± is the half-width of "
             "the 95 % bootstrap interval. Each point's value is a mean over its own episodes, and that sampling "
             "noise acts like one more input: `noise_share` estimates its share of the variance, which every "
             "factor's ST includes even when the factor does nothing (and which sum(S1) leaves out). A factor "
             "matters when its ST stands clearly above `noise_share`; ST - S1 well above it means interactions. "
             "Indices may come out slightly negative or above 1 with few base samples: the interval says how far "
             "to trust them (`asal_batch.study.salib.saltelli_indices`).",
    "sobol_second_order": "S2: the share of the variance that two factors explain together beyond their own S1 "
                          "(`SALib.analyze.sobol`); ± is the half-width of the 95 % bootstrap interval. With a "
                          "few base samples these intervals are wide; trust an S2 only where it excludes 0.",
    "episode_drivers": "Which random inputs of the episodes (the drawn parameters `p_*` of the outcome table, "
                       "and counts of failed lamps and loose masks, wherever they vary; "
                       "`asal_batch.study.salib.drawn_inputs`) move the episode outcome: `limit_state` "
                       "when the outcome table has it (>= 0 success, < 0 failure: the inputs that bring episodes "
                       "nearest to failure), else success as 0/1. Given-data indices of SALib over the "
                       "episodes, pooled over the points: delta (Borgonovo's moment-independent measure) ranks "
                       "a continuous outcome, S1 (first-order, equal-count classes) a 0/1 one; rbd_fast_S1 and "
                       "pawn_median are cross-checks. A dummy input of independent noise shows the chance "
                       "level: `above_dummy` means the input's 95 % interval lies wholly above the dummy's. "
                       f"The {N_DRIVERS} best-ranked inputs are listed; `tables/episode_drivers.csv` has all "
                       "(`asal_batch.study.salib.episode_indices`).",
}


def build_report(results_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, fmt: str = "png",
                 allow_partial: bool = False) -> dict[str, str]:
    """Write the report of a study run: tables (CSV and Markdown), figures and ``report.md``.

    Args:
        results_dir: Directory written by ``asal-batch run``.
        out_dir: Where to write; default ``results_dir/report``. Files of an earlier
            report there are overwritten.
        fmt: Figure format, ``"png"`` or ``"svg"``.
        allow_partial: Report an unfinished run (its completed batches).

    Returns:
        Relative path in ``out_dir`` (``"report.md"``, ``"tables/failures.csv"``,
        ``"figures/capture_margin.png"``, ...) -> the path written.

    Raises:
        StoreError: When ``results_dir`` is not a complete results directory.
        ValueError: For a bad ``fmt`` or an outcome table without the needed columns.
        OSError: When ``out_dir`` cannot be written.
    """
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r} is not one of {', '.join(FORMATS)}")
    if (Path(results_dir) / "failure_probability.csv").exists():
        # A [rare_event] study: failure probabilities per install, not an episode table.
        from asal_batch.study.rare import rare_report

        return rare_report(results_dir, out_dir)
    run = load_run(results_dir, allow_partial=allow_partial)
    out = Path(out_dir) if out_dir is not None else run.root / "report"
    if out.exists() and not out.is_dir():
        raise ValueError(f"report directory {str(out)!r} is a file")
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}

    def put(rel: str, text: str) -> None:
        path = out / rel
        path.write_text(text, encoding="utf-8")
        written[rel] = str(path)

    tables = report_tables(run)
    views = table_views(run, tables)
    for name, table in tables.items():
        rel = f"tables/{name}.csv"
        table.to_csv(out / rel, index=False)
        written[rel] = str(out / rel)
        view, digits = views[name]
        put(f"tables/{name}.md", f"# {_TITLES[name]}\n\n{markdown_table(view, digits)}\n")

    figs: dict[str, list[str]] = {}
    for section, stem, draw in report_figures(run, tables):
        rel = f"figures/{stem}.{fmt}"
        if draw(out / rel) is not False:
            written[rel] = str(out / rel)
            figs.setdefault(section, []).append(rel)

    put("report.md", _report_markdown(run, tables, views, figs))
    return dict(sorted(written.items()))


def _report_markdown(run: RunData, tables, views, figs) -> str:
    """report.md: what was run, how to load the data, then each table with its figures."""
    df = run.df
    m = run.manifest
    lines = [f"# Report: {run.name}", ""]
    if run.description:
        lines += [run.description, ""]
    sweep = (f"{run.method} sweep of {', '.join(run.factors)}" if run.method else "a single study point")
    lines += [
        (f"- results: `{run.root}` ({len(df)} episodes, {df['install'].nunique()} installs, "
         f"{len(run.points)} of {m['points']} study points; {sweep})"),
        ("- rates carry 95 % Wilson score intervals; the whole truss the Lindstrom-Madden interval "
         "(`asal_batch.study.summary`)"),
        "- every table is also in `tables/` as CSV (all columns, unrounded) and Markdown",
        "",
        "Load the outcome table (one row per episode, every column of the run) into pandas with one call:",
        "",
        "```python",
        "from asal_batch.study.store import load_results",
        f"df = load_results({str(run.root)!r})",
        "```",
        "",
    ]
    for note in run.notes:
        lines += [f"> {note}", ""]
    if run.points and len(run.points) > 1:
        lines += ["Study points:", ""]
        lines += [f"- {point_label(run, p)}" for p in run.points]
        lines.append("")

    for name in _TITLES:
        if name not in tables:
            continue
        view, digits = views[name]
        lines += [f"## {_TITLES[name]}", ""]
        if name in _EXPLAIN:
            lines += [_EXPLAIN[name], ""]
        if name == "failures" and len(view) == 0:
            lines += ["No episode failed.", ""]
        elif name == "installs" and len(view) == 0:
            lines += ["Every install succeeded in every episode.", ""]
        else:
            lines += [markdown_table(view, digits), ""]
        for rel in figs.get(name, []):
            lines += [f"![{Path(rel).stem}]({rel})", ""]
        lines += [f"Table: [`tables/{name}.csv`](tables/{name}.csv)", ""]
    return "\n".join(lines)


# -- command line ------------------------------------------------------------------------

def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``asal-batch report``.

    Args:
        p: The subcommand's parser.
    """
    p.add_argument("results", metavar="RESULTS_DIR", help="results directory of asal-batch run")
    p.add_argument("--out", metavar="DIR", default=None, help="report directory (default RESULTS_DIR/report)")
    p.add_argument("--format", dest="fmt", choices=FORMATS, default="png", help="figure format (default png)")
    p.add_argument("--partial", action="store_true",
                   help="report an unfinished run from the batches it has completed")


def run_report(args: argparse.Namespace) -> int:
    """Run ``asal-batch report``: write the report and print where it is.

    Args:
        args: Parsed by a parser given :func:`add_report_arguments`.

    Returns:
        0. Bad input raises ``StoreError``/``ValueError``/``OSError``, which the
        command line prints as one line.
    """
    written = build_report(args.results, args.out, fmt=getattr(args, "fmt", "png"),
                           allow_partial=getattr(args, "partial", False))
    n_tables = sum(1 for k in written if k.startswith("tables/") and k.endswith(".csv"))
    n_figs = sum(1 for k in written if k.startswith("figures/"))
    print(f"wrote {written['report.md']} ({n_tables} tables, {n_figs} figures)")
    return 0
