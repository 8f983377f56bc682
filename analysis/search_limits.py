"""Search-limits study: how often the target search finds the second target, by its roll and yaw limits.

Reads a run of ``studies/search_limits.toml`` (factors ``search_roll_limit_deg`` and
``search_yaw_limit_deg``; the paper's search rolls in 1 deg steps to +/-3 deg, then
yaws 1 deg outward and rolls again, until 3 deg of yaw, §7). Prints one row per
point: the searches (episodes in which one of two targets was located and the
search began), how many found the target (with a 95 % Wilson interval), how many
needed a rotation at all (a search whose target shows at the search base needs
none), the mean search steps, the largest roll and yaw of any commanded search
pose from its search base (``search_roll_max_deg``, ``search_yaw_max_deg``), and
the outcomes (success, failure causes, interventions, collision stops). Then the
acceptance line at the paper's limits: every commanded search pose within 3 deg of
roll and of yaw, with at least 10 searches. Draws

* ``search_limits.png``: the share of searches that found the target (95 % Wilson
  interval) against the roll limit, one line per yaw limit; and, at the paper's
  limits, the pose whose image found the target (the search base, each roll step
  before any yaw, or after 1 / 2 / 3 deg of yaw) or not found.

    python analysis/search_limits.py results/search_limits [--out DIR]
"""

from __future__ import annotations

import _common as C
import numpy as np
import pandas as pd

from asal_batch import constants as K

ROLL = "search_roll_limit_deg"
YAW = "search_yaw_limit_deg"
#: Acceptance: at least this many searches at the paper's limits.
MIN_SEARCHES = 10


def search_rows(df: pd.DataFrame) -> pd.DataFrame:
    """Per point: searches, found (with its Wilson interval), steps, extent, collision stops."""
    rows = []
    for point, g in df.groupby("point", sort=True):
        s = g[g["needed_search"]]
        n, k = len(s), int(s["search_found"].sum())
        lo, hi = C.wilson_interval(k, n)
        rows.append({
            "point": point, "searches": n, "found": k, "found_share": k / n if n else np.nan,
            "found_lo": lo, "found_hi": hi, "rotated": int((s["search_steps"] > 0).sum()),
            "search_steps_mean": float(s["search_steps"].mean()) if n else np.nan,
            "roll_max_deg": float(g["search_roll_max_deg"].max()), "yaw_max_deg": float(g["search_yaw_max_deg"].max()),
            "collision_stops": int(g["collision_stops"].sum()),
        })
    return pd.DataFrame(rows)


def paper_schedule() -> list[tuple[int, int]]:
    """The paper's search poses in order (§7), (roll, yaw) [deg] from the search base:
    roll +1..+3, -1..-3 at yaw 0; then per degree of outward yaw the yaw move and the
    same rolls (``asal_batch.guidance.search.search_step``)."""
    lim_r, lim_y = int(K.SEARCH_ROLL_LIMIT_DEG), int(K.SEARCH_YAW_LIMIT_DEG)
    rolls = [*range(1, lim_r + 1), *(-r for r in range(1, lim_r + 1))]
    steps = [(r, 0) for r in rolls]
    for yaw in range(1, lim_y + 1):
        steps += [(0, yaw), *((r, yaw) for r in rolls)]
    return steps


def found_where(df: pd.DataFrame, points: list[dict]) -> pd.Series | None:
    """At the paper's limits, the share of searches by the pose whose image found the
    target (the search steps commanded before it, in the paper's order), or not found;
    None without that point. Episodes retried from the VAP are left out (their steps add up)."""
    paper = [i for i, p in enumerate(points)
             if p[ROLL] == K.SEARCH_ROLL_LIMIT_DEG and p[YAW] == K.SEARCH_YAW_LIMIT_DEG]
    s = df[(df["point"] == (paper[0] if paper else -1)) & df["needed_search"] & (df["attempts"] == 1)]
    if s.empty:
        return None
    sched = paper_schedule()

    def label(found: bool, steps: int) -> str:
        if not found:
            return "not found"
        if steps == 0:
            return "at the search base"
        roll, yaw = sched[min(steps, len(sched)) - 1]
        return f"roll {roll:+d} deg, yaw 0" if yaw == 0 else f"yaw {yaw} deg"

    labels = [label(f, int(n)) for f, n in zip(s["search_found"], s["search_steps"])]
    order = ["at the search base", *(f"roll {r:+d} deg, yaw 0" for r, y in sched if y == 0),
             *(f"yaw {y} deg" for y in range(1, int(K.SEARCH_YAW_LIMIT_DEG) + 1)), "not found"]
    return pd.Series(labels).value_counts(normalize=True).reindex(order, fill_value=0.0)


def acceptance(table: pd.DataFrame) -> bool:
    """Print and return the acceptance check at the paper's limits (§7: 3 deg roll and yaw)."""
    paper = table[(table[ROLL] == K.SEARCH_ROLL_LIMIT_DEG) & (table[YAW] == K.SEARCH_YAW_LIMIT_DEG)]
    if paper.empty:
        print("acceptance: the study has no point at the paper's limits (3 deg roll, 3 deg yaw)")
        return False
    r = paper.iloc[0]
    ok = (r.roll_max_deg <= K.SEARCH_ROLL_LIMIT_DEG + 1e-4) and (r.yaw_max_deg <= K.SEARCH_YAW_LIMIT_DEG + 1e-4) \
        and r.searches >= MIN_SEARCHES
    print(f"acceptance at the paper's limits: largest search roll {r.roll_max_deg:.3f} deg, yaw {r.yaw_max_deg:.3f} "
          f"deg (<= 3), {int(r.searches)} searches (>= {MIN_SEARCHES}): {'PASS' if ok else 'FAIL'}")
    return bool(ok)


def main(argv=None) -> int:
    """Print the table and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {ROLL, YAW}, "search_limits.py")
    table = C.point_table(df, points).merge(search_rows(df), on="point")
    table = table.sort_values([YAW, ROLL]).reset_index(drop=True)
    shown = table.assign(found_pct=(100 * table.found_share).round(1), found_ci=[
        f"[{100 * a:.1f}, {100 * b:.1f}]" for a, b in zip(table.found_lo, table.found_hi)])
    C.print_table(shown, ["point", ROLL, YAW, "searches", "rotated", "found", "found_pct", "found_ci",
                          "search_steps_mean", "roll_max_deg", "yaw_max_deg"],
                  "Target search by its limits (searches: episodes whose search began; rotated: of those, the "
                  "ones that needed a roll or yaw; found %: share of searches that found the target, 95 % Wilson "
                  "interval; roll/yaw max: largest of any commanded search pose from its base)")
    C.print_table(table, ["point", ROLL, YAW, "episodes", "success", "ci_low", "ci_high", "failures",
                          "interventions", "collision_stops", "robot_time_mean_s"],
                  "Outcomes by point (interventions per episode; collision_stops: approach/search collisions, "
                  "retries included)")
    acceptance(table)
    where = found_where(df, points)
    if where is not None:
        print("at the paper's limits, the pose whose image found the target (% of searches): "
              + ", ".join(f"{k} {100 * v:.1f}" for k, v in where.items()))

    fig, (ax, ax_s) = C.figure(ncols=2)
    for yaw, g in table.groupby(YAW, sort=True):
        x = C.axis_values(g, ROLL)
        y = 100 * g.found_share.to_numpy(float)
        err = [y - 100 * g.found_lo.to_numpy(float), 100 * g.found_hi.to_numpy(float) - y]
        ax.errorbar(x + 0.03 * (yaw - 1.5), y, yerr=err, marker="o", capsize=3, label=f"yaw limit {yaw:g} deg")
    ax.axvline(K.SEARCH_ROLL_LIMIT_DEG, color="k", lw=1, ls=":", label="paper §7: +/-3 deg roll, 3 deg yaw")
    ax.set_xlabel("roll limit +/- [deg] (1 deg steps)")
    ax.set_ylabel("searches that found the target [%] (95 % Wilson)")
    ax.set_title("Target search success vs its limits")
    ax.set_xticks(sorted(table[ROLL].unique()))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if where is not None:
        ax_s.bar(range(len(where)), 100 * where.to_numpy(float), color="tab:blue")
        ax_s.set_xticks(range(len(where)), where.index, rotation=30, ha="right", fontsize=8)
    ax_s.set_ylabel("searches [%]")
    ax_s.set_title("At the paper's limits: where the search found the target")
    ax_s.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"{study.name}: {df.install.nunique()} two-target installs, {study.episodes} episodes per install "
                 f"and point ({len(df)} in all)", fontsize=8)
    C.save(fig, args.out, "search_limits")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
