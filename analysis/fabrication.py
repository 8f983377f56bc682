"""Target fabrication study: success and capture error vs dot placement error, per mask.

Reads a run of ``studies/fabrication.toml`` (factors ``dot_position_sigma_in`` x
``target_mask``), prints one row per point and draws

* ``fabrication_success.png``: success % (95 % Wilson interval) against the dot
  placement sigma, one line per mask (rolled-back vs laminated, its masks
  occasionally misaligned, paper §7, fig. 23);
* ``fabrication_capture.png``: the 95th percentile of |capture error| per axis
  against the dot sigma, with the paper's capture margins (§3) for scale: how much
  of each margin the fabrication errors consume.

    python analysis/fabrication.py results/fabrication [--out DIR]
"""

from __future__ import annotations

import _common as C

DOT, MASK = "dot_position_sigma_in", "target_mask"


def mask_label(mask: str) -> str:
    """Legend text of a target mask."""
    return "rolled-back mask (never shifts)" if mask == "rolled" else "laminated mask (occasionally misaligned)"


def main(argv=None) -> int:
    """Print the table and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {DOT, MASK}, "fabrication.py")
    table = C.point_table(df, points)
    C.print_table(table, ["point", DOT, MASK, "episodes", "success", "ci_low", "ci_high", "failures",
                          "interventions", *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "target fabrication: one row per point (capture error p95 = 95th percentile of |error| [in])")

    fig, (ax,) = C.figure()
    for mask, g in table.groupby(MASK, sort=False):
        C.success_errorbar(ax, C.axis_values(g, DOT), g, label=mask_label(mask))
    C.success_axis(ax, table)
    ax.set_xlabel("dot placement error sigma per dot and axis [in]")
    ax.set_title("Success vs target fabrication error")
    ax.legend(loc="lower left")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "fabrication_success")

    fig, axes = C.figure(ncols=3, width=4.2)
    for ax, axis in zip(axes, C.AXES):
        for (mask, g), style in zip(table.groupby(MASK, sort=False), ("-o", "--s")):
            ax.plot(C.axis_values(g, DOT), g[f"capture_err_{axis}_p95_in"], style, color=C.AXIS_COLOURS[axis],
                    label=mask_label(mask))
        ax.axhline(C.PAPER_MARGIN_IN[axis], color="k", lw=1, ls=":",
                   label=f"capture margin +/-{C.PAPER_MARGIN_IN[axis]} in (paper §3)")
        ax.set_ylim(0, 1.1 * C.PAPER_MARGIN_IN[axis])
        ax.set_xlabel("dot placement error sigma [in]")
        ax.set_ylabel(f"95th percentile |capture error {axis.upper()}| [in]")
        ax.set_title(f"{axis.upper()} axis")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("Capture error consumed by target fabrication errors\n" + C.caption(study, len(df)), fontsize=9)
    C.save(fig, args.out, "fabrication_capture")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
