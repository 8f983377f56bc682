"""Target mask study: laminated masks knocked loose against the rolled-back mask (paper §7, fig. 23).

Reads a run of ``studies/mask.toml`` (factors ``target_mask``, "rolled" or
"laminated", and ``mask_misalign_prob``, the chance per laminated target and
episode that incidental contact misaligned its mask). Prints

* one row per point: success (95 % Wilson interval), misaligned masks per
  episode, failures by cause, interventions per episode, the 95th percentile
  of |capture error| per axis;
* for the laminated points, the episodes with a misaligned mask against those
  without: the failures come from the misaligned ones;

and draws ``mask.png``: success per point, and the |capture error| of each
receptacle against its target's mask shift, with the paper's capture margins
(§3).

    python analysis/mask.py results/mask [--out DIR]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

import _common as C

MASK, PROB = "target_mask", "mask_misalign_prob"


def label(row) -> str:
    """Short text of a point: its mask and, for the laminated one, the probability."""
    if row[MASK] == "rolled":
        return f"rolled (p {row[PROB]:g} unused)"
    return f"laminated, p {row[PROB]:g}"


def sides_frame(df: pd.DataFrame) -> pd.DataFrame:
    """One row per receptacle end: its target's mask shift [in] and |capture error| per axis [in]."""
    parts = []
    for s, side in enumerate("lr"):
        shift = np.hypot(df[f"p_mask_shift_{2 * s}"], df[f"p_mask_shift_{2 * s + 1}"]) / C.K.INCH
        part = pd.DataFrame({"point": df.point, "shift_in": shift, "success": df.success})
        for axis in C.AXES:
            part[axis] = df[f"capture_err_{axis}_{side}_in"].abs()
        parts.append(part[df[f"capture_err_x_{side}_in"].notna()])
    return pd.concat(parts, ignore_index=True)


def main(argv=None) -> int:
    """Print the tables and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {MASK}, "mask.py")
    table = C.fill_factor(C.point_table(C.fill_factor(df, study, PROB), points), study, PROB)
    table["misaligned_per_episode"] = table.point.map(df.groupby("point").masks_misaligned.mean())
    C.print_table(table, ["point", MASK, PROB, "episodes", "success", "ci_low", "ci_high", "misaligned_per_episode",
                          "failures", "interventions", *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "target masks: one row per point (capture error p95 = 95th percentile of |error| [in])")
    lam = df[df[MASK] == "laminated"].copy()
    if len(lam):
        lam["with_misaligned_mask"] = lam.masks_misaligned > 0
        split = C.point_table(lam, points, by=["with_misaligned_mask"])
        C.print_table(split, ["point", PROB, "with_misaligned_mask", "episodes", "success", "ci_low", "ci_high",
                              "failures", "interventions", *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                      "laminated points: episodes with a misaligned mask against those without")

    fig, (ax_s, ax_e) = C.figure(ncols=2)
    x = np.arange(len(table))
    C.success_errorbar(ax_s, x, table, color="k", ls="none")
    ax_s.set_xticks(x, [label(r) for _, r in table.iterrows()], rotation=15, fontsize=8)
    C.success_axis(ax_s, table)
    ax_s.set_title("Success: rolled-back vs laminated mask")
    ends = sides_frame(df)
    moved = ends[ends.shift_in > 0]
    for axis in C.AXES:
        ax_e.scatter(moved.shift_in, moved[axis], s=8, alpha=0.5, color=C.AXIS_COLOURS[axis],
                     label=f"|{axis.upper()} error| (margin +/-{C.PAPER_MARGIN_IN[axis]} in, paper §3)")
        ax_e.axhline(C.PAPER_MARGIN_IN[axis], color=C.AXIS_COLOURS[axis], lw=1, ls=":")
    still = ends[ends.shift_in == 0]
    if len(still):
        ax_e.scatter(np.zeros(3), [float(still[a].quantile(0.95)) for a in C.AXES], marker="_", s=200,
                     color=[C.AXIS_COLOURS[a] for a in C.AXES], label="95th pct, masks not moved")
    ax_e.set_xlabel("mask misalignment of the target [in]")
    ax_e.set_ylabel("|capture error| of that receptacle [in]")
    ax_e.set_title("What a knocked-loose mask does to the capture")
    ax_e.grid(True, alpha=0.3)
    ax_e.legend(fontsize=7, loc="upper left")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "mask")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
