"""Tolerance sensitivity: success as each capture margin shrinks and grows (paper §3).

Reads one or more runs of ``studies/tolerance_sensitivity_{x,y,z}.toml``, each
sweeping one margin (``capture_margin_x_in``, ``_y_in`` or ``_z_in``) with the other
two at the paper's values; pass all three to see them side by side. Prints, per
axis, one row per margin with the measured success and, for comparison, the share
of episodes whose |capture error| along that axis is within the margin (the error
measured at the point nearest the paper's margin, before any operator assist: the
success an operator who never helps would see; assists and retries lift the
measured success above it). Then prints how much of each paper margin
the guidance consumes (percentiles of |capture error| / margin) and draws

* ``tolerance_success.png``: success % (95 % Wilson interval) against the margin,
  one panel per axis, with the paper's margin and the exceedance prediction;
* ``tolerance_margin_consumed.png``: the complementary CDF of |capture error| as a
  fraction of the paper's margin, per axis: where each margin is used up.

    python analysis/tolerance_sensitivity.py results/tolerance_sensitivity_x \\
        results/tolerance_sensitivity_y results/tolerance_sensitivity_z [--out DIR]
"""

from __future__ import annotations

import sys

import _common as C
import numpy as np
import pandas as pd

#: Sweep factor of each axis.
FACTOR = {axis: f"capture_margin_{axis}_in" for axis in C.AXES}


def study_axis(points: list[dict], where: str) -> str:
    """The axis whose margin a study sweeps (exactly one of them)."""
    axes = [a for a in C.AXES if FACTOR[a] in C.factors(points)]
    if len(axes) != 1:
        print(f"tolerance_sensitivity.py: error: {where} must sweep exactly one of "
              f"{', '.join(FACTOR.values())}; its factors: {', '.join(C.factors(points)) or 'none'}",
              file=sys.stderr)
        raise SystemExit(2)
    return axes[0]


def axis_table(df: pd.DataFrame, points: list[dict], axis: str) -> tuple[pd.DataFrame, np.ndarray]:
    """Per-margin table of one axis, and the |capture errors| the prediction uses."""
    factor = FACTOR[axis]
    table = C.point_table(df, points).sort_values(factor).reset_index(drop=True)
    # The capture errors of the point nearest the paper's margin stand for the guidance
    # there; at much smaller margins the operator's assists and retries change them.
    ref = int(table.loc[(table[factor] - C.PAPER_MARGIN_IN[axis]).abs().idxmin(), "point"])
    err = C.max_abs_capture_err(df[df.point == ref], axis).dropna().to_numpy()
    table["predicted_success"] = [1.0 - float(np.mean(err > m)) for m in table[factor]]
    table["miss_" + axis] = [int((df[(df.point == p)].failure == f"capture_miss_{axis}").sum()) for p in table.point]
    table["assists"] = [float(df[df.point == p].interventions_assist.mean()) for p in table.point]
    table["margin_consumed_p95"] = float(np.quantile(err, 0.95)) / table[factor]
    return table, err


def smallest_margin(table: pd.DataFrame, axis: str, level: float) -> str:
    """The smallest margin run from which every larger one succeeds at ``level`` or more."""
    ok = (table.success >= level).to_numpy()[::-1]  # largest margin first
    n = len(ok) if ok.all() else int(np.argmin(ok))  # margins from the largest down that all pass
    if n == 0:
        return "none of the margins run"
    return f"{table[FACTOR[axis]].iloc[len(table) - n]:g} in"


def main(argv=None) -> int:
    """Print the tables and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv, many=True)
    runs = {}
    for results in args.results:
        df, study, points = C.load(results)
        axis = study_axis(points, results)
        if axis in runs:
            print(f"tolerance_sensitivity.py: error: two results directories sweep the {axis.upper()} margin",
                  file=sys.stderr)
            return 2
        table, err = axis_table(df, points, axis)
        runs[axis] = (df, study, table, err)
        C.print_table(table, [FACTOR[axis], "episodes", "success", "ci_low", "ci_high", "predicted_success",
                              f"miss_{axis}", "failures", "assists", "interventions", "margin_consumed_p95"],
                      f"{axis.upper()} capture margin ({results}): predicted_success = share of episodes with "
                      f"|capture error {axis.upper()}| within the margin (no assist); assists per episode; "
                      "margin_consumed_p95 = 95th pct |error| / margin")
        print(f"smallest {axis.upper()} margin from which success stays at 99 % or more: "
              f"{smallest_margin(table, axis, 0.99)} (paper: +/-{C.PAPER_MARGIN_IN[axis]} in)")
        print()

    print("== margin consumed at the paper's margins: |capture error| / margin, per axis")
    for axis, (_, _, _, err) in runs.items():
        q = np.quantile(err, [0.5, 0.95, 0.99, 1.0]) / C.PAPER_MARGIN_IN[axis]
        print(f"  {axis.upper()} (+/-{C.PAPER_MARGIN_IN[axis]} in): median {100 * q[0]:.0f} %, "
              f"p95 {100 * q[1]:.0f} %, p99 {100 * q[2]:.0f} %, max {100 * q[3]:.0f} % of {len(err)} episodes")
    print()

    first = next(iter(runs.values()))
    n_all = sum(len(r[0]) for r in runs.values())
    sub = (f"{', '.join(r[1].name for r in runs.values())}\ninstalls {first[1].installs}, "
           f"{first[1].episodes} episodes per install and point ({n_all} in all)")
    fig, axes = C.figure(ncols=len(runs), width=4.6)
    for ax, (axis, (_, _, table, _)) in zip(axes, runs.items()):
        x = C.axis_values(table, FACTOR[axis])
        C.success_errorbar(ax, x, table, color=C.AXIS_COLOURS[axis], label="measured")
        ax.plot(x, 100 * table.predicted_success, "k--", lw=1, label="|capture error| within margin (no assist)")
        ax.axvline(C.PAPER_MARGIN_IN[axis], color="k", lw=1, ls=":", label=f"paper §3: +/-{C.PAPER_MARGIN_IN[axis]} in")
        ax.set_ylim(max(0.0, 100 * min(table.ci_low.min(), table.predicted_success.min()) - 5), 102)
        ax.set_ylabel("success % (95 % Wilson interval)")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel(f"{axis.upper()} capture margin +/- [in]")
        ax.set_title(f"{axis.upper()} margin")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Success vs capture margin, one axis at a time\n" + sub, fontsize=9)
    C.save(fig, args.out, "tolerance_success")

    fig, (ax,) = C.figure()
    for axis, (_, _, _, err) in runs.items():
        frac = np.sort(err) / C.PAPER_MARGIN_IN[axis]
        exceed = 1.0 - np.arange(1, len(frac) + 1) / len(frac)
        ax.step(100 * frac, np.maximum(exceed, 0.5 / len(frac)), where="post", color=C.AXIS_COLOURS[axis],
                label=f"{axis.upper()}: margin +/-{C.PAPER_MARGIN_IN[axis]} in")
    ax.axvline(100, color="k", lw=1, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("|capture error| as % of the paper's margin (larger of the two ends)")
    ax.set_ylabel("fraction of episodes exceeding")
    ax.set_title("Capture margin consumed by the guidance (paper margins)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.suptitle(sub, fontsize=8)
    C.save(fig, args.out, "tolerance_margin_consumed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
