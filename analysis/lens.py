"""Lens study: 6 mm vs 12 mm lens (paper §3), crossed with the lighting of paper §7.

Reads a run of ``studies/lens.toml`` (factor ``lens``, optionally crossed with
``lighting``). The paper chose the 12 mm lens for X (range) accuracy; the question
is what the 6 mm lens costs in success and in capture error, per axis. Prints one
row per point and draws

* ``lens_success.png``: success % (95 % Wilson interval) per point, grouped by lens;
* ``lens_capture.png``: the distribution (complementary CDF) of |capture error| per
  axis for each point, with the paper's capture margins (§3): the X panel is the
  paper's argument for the 12 mm lens.

    python analysis/lens.py results/lens [--out DIR]
"""

from __future__ import annotations

import _common as C
import numpy as np

from asal_batch import constants as K

LENS = "lens"


def label(point: dict) -> str:
    """Legend text of a point: its factor values."""
    return ", ".join(f"{v}" if k == LENS else f"{k} {v}" for k, v in point.items())


def main(argv=None) -> int:
    """Print the table and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {LENS}, "lens.py")
    table = C.point_table(df, points)
    fac = C.factors(points)
    C.print_table(table, ["point", *fac, "episodes", "success", "ci_low", "ci_high", "failures", "interventions",
                          "robot_time_mean_s", *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "lens: one row per point (capture error p95 = 95th percentile of |error| [in])")

    fig, (ax,) = C.figure()
    order = table.sort_values([LENS, *[f for f in fac if f != LENS]]).reset_index(drop=True)
    x = np.arange(len(order))
    colours = {lens: c for lens, c in zip(sorted(order[LENS].unique()), ("tab:purple", "tab:cyan", "tab:gray"))}
    for i, row in order.iterrows():
        C.success_errorbar(ax, [x[i]], order.iloc[[i]], color=colours[row[LENS]], ls="none", ms=8)
    ax.set_xticks(x, [label(points[int(p)]) for p in order.point], rotation=15, fontsize=8)
    C.success_axis(ax, table)
    ax.set_title("Success per lens and lighting")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "lens_success")

    fig, axes = C.figure(ncols=3, width=4.2)
    for ax, axis in zip(axes, C.AXES):
        for p, point in enumerate(points):
            err = np.sort(C.max_abs_capture_err(df[df.point == p], axis).dropna().to_numpy())
            if not len(err):
                continue
            exceed = 1.0 - np.arange(1, len(err) + 1) / len(err)
            ls = "-" if point[LENS] == K.DEFAULT_LENS else "--"
            ax.step(err, np.maximum(exceed, 0.5 / len(err)), where="post", ls=ls, label=label(point))
        ax.axvline(C.PAPER_MARGIN_IN[axis], color="k", lw=1, ls=":", label=f"margin {C.PAPER_MARGIN_IN[axis]} in")
        ax.set_yscale("log")
        # Beyond 2.5 margins the tail says only "missed": the curve's level there is the share.
        ax.set_xlim(0, 2.5 * C.PAPER_MARGIN_IN[axis])
        ax.set_xlabel(f"|capture error {axis.upper()}| [in] (larger of the two ends)")
        ax.set_ylabel("fraction of episodes exceeding")
        ax.set_title(f"{axis.upper()} axis")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("Capture error distribution per lens\n" + C.caption(study, len(df)), fontsize=9)
    C.save(fig, args.out, "lens_capture")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
