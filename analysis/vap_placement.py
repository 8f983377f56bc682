"""VAP placement study: success, search, operator load and robot time vs the VAP range.

Reads a run of ``studies/vap_placement.toml`` (factor ``vap_range_in``, the range of
the vision approach point from the targets; the paper's is 12 in, §2, §5.1 fig. 18,
§8). Closer, the targets look larger but the field of view about
the expected receptacle shrinks and a second target may be out of view; farther,
the approach takes longer. Prints one row per point (with the share of episodes
that needed the target search and the identification failures) and draws

* ``vap_success.png``: success % (95 % Wilson interval) against the VAP range,
  with the share of episodes that needed the search and the interventions per episode;
* ``vap_time_capture.png``: mean robot time and approach steps, and the 95th
  percentile of |capture error| per axis as a share of the paper's margins (§3).

    python analysis/vap_placement.py results/vap_placement [--out DIR]
"""

from __future__ import annotations

import _common as C

VAP = "vap_range_in"
PAPER_VAP_IN = 12.0  # paper §2, §5.1 fig. 18, §8: the VAP 12 in from the targets


def main(argv=None) -> int:
    """Print the table and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {VAP}, "vap_placement.py")
    table = C.point_table(df, points).sort_values(VAP).reset_index(drop=True)
    extra = df.groupby("point").agg(needed_search=("needed_search", "mean"), search_found=("search_found", "mean"),
                                    search_steps=("search_steps", "mean"), approach_steps=("approach_steps", "mean"),
                                    id_fail_far=("id_fail_above_8in", "mean"),
                                    id_fail_near=("id_fail_below_8in", "mean"))
    table = table.join(extra, on="point")
    C.print_table(table, ["point", VAP, "episodes", "success", "ci_low", "ci_high", "failures", "interventions",
                          "needed_search", "search_steps", "approach_steps", "id_fail_far", "id_fail_near",
                          "robot_time_mean_s", *(f"capture_err_{a}_p95_in" for a in C.AXES)],
                  "VAP range: one row per point (needed_search: share of episodes; search/approach steps, "
                  "identification failures: per episode)")

    x = C.axis_values(table, VAP)
    fig, (ax, ax_s) = C.figure(ncols=2)
    C.success_errorbar(ax, x, table, color="k")
    ax.axvline(PAPER_VAP_IN, color="k", lw=1, ls=":", label="paper §2, §5.1, §8: 12 in")
    C.success_axis(ax, table)
    ax.set_xlabel("VAP range from the targets [in]")
    ax.set_title("Success vs VAP range")
    ax.legend(fontsize=8, loc="lower right")
    ax_s.plot(x, 100 * table.needed_search, "-o", label="episodes that needed the target search [%]")
    ax_s.plot(x, 100 * table.interventions, "-s", label="operator interventions per 100 episodes")
    ax_s.axvline(PAPER_VAP_IN, color="k", lw=1, ls=":")
    ax_s.set_xlabel("VAP range [in]")
    ax_s.set_ylabel("per 100 episodes")
    ax_s.set_title("Search and operator load")
    ax_s.grid(True, alpha=0.3)
    ax_s.legend(fontsize=8)
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "vap_success")

    fig, (ax_t, ax_e) = C.figure(ncols=2)
    ax_t.plot(x, table.robot_time_mean_s, "-o", color="tab:blue", label="mean robot time [s]")
    ax_t.set_xlabel("VAP range [in]")
    ax_t.set_ylabel("mean robot time per install [s]", color="tab:blue")
    ax_t.grid(True, alpha=0.3)
    ax_n = ax_t.twinx()
    ax_n.plot(x, table.approach_steps, "--s", color="tab:red")
    ax_n.set_ylabel("approach steps per episode", color="tab:red")
    ax_t.set_title("Robot time and approach steps")
    C.margin_consumed_axis(ax_e, x, table, "VAP range [in]")
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "vap_time_capture")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
