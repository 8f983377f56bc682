"""Lighting study: one fixed light level against the paper's variable intensity (paper §7).

Reads a run of ``studies/lighting.toml`` (factors ``lighting``, "fixed" or
"variable", and ``fixed_intensity``, the level of the fixed points; the variable
points repeat the laboratory). Prints one row per point: success (95 % Wilson
interval), failures by cause, interventions per episode by kind, images whose
target was in view but not identified (above and below 8 in, where §7's fixed
light saturates and bleeds), and robot time. Draws ``lighting.png``: success
and identification failures per image against the fixed level, with the
variable schedule as a reference band.

    python analysis/lighting.py results/lighting [--out DIR]
"""

from __future__ import annotations

import numpy as np

import _common as C

MODE, LEVEL = "lighting", "fixed_intensity"


def main(argv=None) -> int:
    """Print the table and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {MODE}, "lighting.py")
    table = C.fill_factor(C.point_table(C.fill_factor(df, study, LEVEL), points), study, LEVEL)
    per_point = df.groupby("point")
    images = per_point["images"].sum()
    table["id_fail_near_per_image"] = table.point.map(per_point["id_fail_below_8in"].sum() / images)
    table["id_fail_far_per_image"] = table.point.map(per_point["id_fail_above_8in"].sum() / images)
    C.print_table(table, ["point", MODE, LEVEL, "episodes", "success", "ci_low", "ci_high", "failures",
                          *C.INTERVENTIONS, "id_fail_near_per_image", "id_fail_far_per_image",
                          "robot_time_mean_s"],
                  "lighting: one row per point (id fail = target in view but not identified, per image)")

    fig, (ax_s, ax_i) = C.figure(ncols=2)
    fixed = table[table[MODE] == "fixed"].sort_values(LEVEL)
    variable = table[table[MODE] == "variable"]
    x = C.axis_values(fixed, LEVEL)
    C.success_errorbar(ax_s, x, fixed, label="fixed level", color="tab:red")
    if len(variable):
        lo, hi = 100 * variable["ci_low"].min(), 100 * variable["ci_high"].max()
        ax_s.axhspan(lo, hi, color="tab:blue", alpha=0.2, label="variable intensity (all its points)")
    C.success_axis(ax_s, table)
    ax_s.set_xlabel("fixed light level (1.0 suits 12 in, paper §7)")
    ax_s.set_title("Success")
    ax_s.legend(fontsize=8)
    for col, name, style in (("id_fail_near_per_image", "below 8 in", "-"), ("id_fail_far_per_image", "8 in and above", "--")):
        ax_i.plot(x, fixed[col], "o" + style, color="tab:red", label=f"fixed, {name}")
        if len(variable):
            ax_i.axhline(float(np.mean(variable[col])), color="tab:blue", ls=style, label=f"variable, {name}")
    ax_i.set_xlabel("fixed light level")
    ax_i.set_ylabel("targets in view but not identified, per image")
    ax_i.set_title("Identification failures (bleeding up close, too dim far)")
    ax_i.grid(True, alpha=0.3)
    ax_i.legend(fontsize=7)
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "lighting")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
