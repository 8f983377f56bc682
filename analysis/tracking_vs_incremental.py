"""Tracking vs incremental approach: robot time saved and success (paper §5.1 vs §9).

Reads a run of ``studies/tracking_vs_incremental.toml`` (factor ``approach``). The
paper's approach moves, stops and processes the images at each step (§5.1); §9
proposes tracking, processing images taken while moving, to speed up the
vision-path segment. Prints one row per point and per (point, scenario), the robot
time saved by tracking, and draws

* ``tracking_time.png``: the distribution of robot time per install for each
  approach, and the mean robot time per scenario;
* ``tracking_success.png``: success % (95 % Wilson interval) per scenario and
  approach, and the 95th percentile of |capture error| per axis against the
  paper's capture margins (§3).

    python analysis/tracking_vs_incremental.py results/tracking_vs_incremental [--out DIR]
"""

from __future__ import annotations

import _common as C
import numpy as np
import pandas as pd

APPROACH = "approach"


def main(argv=None) -> int:
    """Print the tables and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {APPROACH}, "tracking_vs_incremental.py")
    table = C.point_table(df, points)
    steps = df.groupby("point")[["approach_steps", "images"]].mean()
    table["approach_steps"] = table.point.map(steps.approach_steps)
    table["images"] = table.point.map(steps.images)
    by_scen = C.point_table(df, points, by=["scenario"])
    cols = ["episodes", "success", "ci_low", "ci_high", "failures", "interventions", "robot_time_mean_s",
            "robot_time_p95_s"]
    C.print_table(table, ["point", APPROACH, *cols, "approach_steps", "images",
                          *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "approach: one row per point (capture error p95 = 95th percentile of |error| [in])")
    C.print_table(by_scen, ["point", APPROACH, "scenario", *cols], "per scenario")
    means = table.set_index(APPROACH)["robot_time_mean_s"]
    if {"incremental", "tracking"} <= set(means.index):
        saved = means["incremental"] - means["tracking"]
        print(f"tracking saves {saved:.1f} s of robot time per install on average "
              f"({100 * saved / means['incremental']:.1f} % of the incremental {means['incremental']:.1f} s); "
              f"per truss of 102 installs: {102 * saved / 3600:.2f} h")
        print()

    colours = {"incremental": "tab:blue", "tracking": "tab:red"}
    fig, (ax_h, ax_s) = C.figure(ncols=2)
    bins = np.linspace(df.robot_time_s.min(), df.robot_time_s.quantile(0.995), 60)
    for p, point in enumerate(points):
        t = df.loc[df.point == p, "robot_time_s"]
        ax_h.hist(t, bins=bins, histtype="step", lw=1.5, color=colours.get(point[APPROACH]),
                  label=f"{point[APPROACH]} (mean {t.mean():.1f} s)")
    ax_h.set_xlabel("robot time per install [s] (vision approach + search + grasp)")
    ax_h.set_ylabel("episodes")
    ax_h.set_title("Robot time per install")
    ax_h.legend(fontsize=8)
    ax_h.grid(True, alpha=0.3)
    scen = list(dict.fromkeys(by_scen.scenario))
    width = 0.8 / len(points)
    for p, point in enumerate(points):
        g = by_scen[by_scen.point == p].set_index("scenario").reindex(scen)
        ax_s.bar(np.arange(len(scen)) + (p - (len(points) - 1) / 2) * width, g.robot_time_mean_s, width,
                 color=colours.get(point[APPROACH]), label=point[APPROACH])
    ax_s.set_xticks(np.arange(len(scen)), scen)
    ax_s.set_ylabel("mean robot time per install [s]")
    ax_s.set_title("Robot time per scenario")
    ax_s.legend(fontsize=8)
    ax_s.grid(True, alpha=0.3, axis="y")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "tracking_time")

    fig, (ax_p, ax_e) = C.figure(ncols=2)
    groups = [*scen, "all"]
    for p, point in enumerate(points):
        g = by_scen[by_scen.point == p].set_index("scenario").reindex(scen).reset_index()
        g = pd.concat([g, table[table.point == p].assign(scenario="all")], ignore_index=True)
        C.success_errorbar(ax_p, np.arange(len(groups)) + (p - (len(points) - 1) / 2) * 0.15, g, ls="none",
                           color=colours.get(point[APPROACH]), label=point[APPROACH])
    ax_p.set_xticks(np.arange(len(groups)), groups)
    C.success_axis(ax_p, by_scen)
    ax_p.set_title("Success per scenario")
    ax_p.legend(fontsize=8, loc="lower left")
    for p, point in enumerate(points):
        row = table[table.point == p].iloc[0]
        ratio = [100 * row[f"capture_err_{a}_p95_in"] / C.PAPER_MARGIN_IN[a] for a in C.AXES]
        ax_e.bar(np.arange(3) + (p - (len(points) - 1) / 2) * width, ratio, width,
                 color=colours.get(point[APPROACH]), label=point[APPROACH])
    ax_e.axhline(100, color="k", lw=1, ls=":")
    ax_e.set_xticks(np.arange(3), [f"{a.upper()} (+/-{C.PAPER_MARGIN_IN[a]} in)" for a in C.AXES])
    ax_e.set_ylabel("95th pct |capture error| / paper margin [%]")
    ax_e.set_title("Capture margin consumed")
    ax_e.legend(fontsize=8)
    ax_e.grid(True, alpha=0.3, axis="y")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "tracking_success")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
