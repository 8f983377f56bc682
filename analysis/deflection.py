"""Gravity deflection study: success, robot time and capture error from 0 g to 1.5 g, per scenario.

Reads a run of ``studies/deflection.toml`` (factor ``gravity_scale``). The plan is
resolved at each point's gravity, so the scenario of an install (direct / greater /
less / single) can differ between points; the tables count installs per scenario at
each point. Prints one row per point and one per (point, scenario), and draws

* ``deflection_success.png``: success % (95 % Wilson interval) against gravity,
  for all installs and per scenario;
* ``deflection_time_capture.png``: mean robot time per scenario, and the 95th
  percentile of |capture error| per axis against gravity with the paper's capture
  margins (§3) for scale.

    python analysis/deflection.py results/deflection [--out DIR]
"""

from __future__ import annotations

import _common as C

G = "gravity_scale"


def main(argv=None) -> int:
    """Print the tables and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {G}, "deflection.py")
    table = C.point_table(df, points)
    by_scen = C.point_table(df, points, by=["scenario"])
    by_scen["installs"] = [df[(df.point == p) & (df.scenario == s)].install.nunique()
                           for p, s in zip(by_scen.point, by_scen.scenario)]
    cols = ["episodes", "success", "ci_low", "ci_high", "failures", "interventions", "robot_time_mean_s"]
    C.print_table(table, ["point", G, *cols, *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "gravity deflection: one row per point (capture error p95 = 95th percentile of |error| [in])")
    C.print_table(by_scen, ["point", G, "scenario", "installs", *cols], "per scenario (resolved at each gravity)")

    fig, (ax,) = C.figure()
    C.success_errorbar(ax, C.axis_values(table, G), table, label="all installs", color="k", lw=2)
    for k, (scen, g) in enumerate(by_scen.groupby("scenario", sort=False)):
        # Offset the scenario lines a little so that their intervals do not overlap.
        C.success_errorbar(ax, C.axis_values(g, G) + 0.02 * (k + 1), g, label=scen, alpha=0.8, lw=1)
    C.success_axis(ax, by_scen)
    ax.set_xlabel("gravity scale [g] (1 = the laboratory, paper §1.2; 0 = orbit)")
    ax.set_title("Success vs gravity deflection")
    ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "deflection_success")

    fig, (ax_t, ax_e) = C.figure(ncols=2)
    for scen, g in by_scen.groupby("scenario", sort=False):
        ax_t.plot(C.axis_values(g, G), g["robot_time_mean_s"], "-o", label=scen)
    ax_t.plot(C.axis_values(table, G), table["robot_time_mean_s"], "-k", lw=2, label="all installs")
    ax_t.set_xlabel("gravity scale [g]")
    ax_t.set_ylabel("mean robot time per install [s]")
    ax_t.set_title("Robot time per scenario")
    ax_t.grid(True, alpha=0.3)
    ax_t.legend(fontsize=8)
    C.margin_consumed_axis(ax_e, C.axis_values(table, G), table, "gravity scale [g]")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "deflection_time_capture")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
