"""Lamp failure study: identification failures, the operator's overlay and their causes vs failed lamps.

Reads a run of ``studies/lamp_failures.toml`` (factor ``lamp_failure_prob``, the
probability that each of the five lamps of each camera housing fails for the
episode; paper §6: identification failed "only when the illumination system on
the end-effector failed"). Prints

* one row per point: success (95 % Wilson interval), lamps failed, every
  intervention kind per episode (``manual_id`` is the remote manual mode, the
  operator's overlay), manual identifications per truss (102 installs), the
  failures by cause per 1,000 episodes, the target searches and robot time;
* the same per number of failed lamps in the episode (all points pooled): where
  the manual identifications and the failures come from;

and draws ``lamp_failures.png``: interventions per episode by kind (log scale)
and failures per 1,000 episodes by cause against ``lamp_failure_prob``.

    python analysis/lamp_failures.py results/lamp_failures [--out DIR]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

import _common as C

PROB = "lamp_failure_prob"
INSTALLS_PER_TRUSS = 102  # paper §1.2, §2: the 102-strut truss


def workload_table(df: pd.DataFrame, by: str) -> pd.DataFrame:
    """Per group of ``by``: episodes, success, lamps failed, interventions by kind, failures by cause."""
    rows = []
    causes = sorted(set(df.loc[~df.success, "failure"]))
    for key, g in df.groupby(by, sort=True):
        row = {by: key, **{k: v for k, v in C.outcome_row(g).items()
                           if k in ("episodes", "success", "ci_low", "ci_high", *C.INTERVENTIONS)}}
        row["lamps_failed"] = float(g.lamps_failed.mean())
        row["manual_id_per_truss"] = INSTALLS_PER_TRUSS * row["manual_id"]
        for cause in causes:
            row[f"fail_{cause}_per_1000"] = 1000.0 * float((g.failure == cause).mean())
        row["needed_search"] = float(g.needed_search.mean())
        row["robot_time_mean_s"] = float(g.robot_time_s.mean())
        rows.append(row)
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    """Print the tables and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {PROB}, "lamp_failures.py")
    table = workload_table(df, PROB)
    fails = [c for c in table.columns if c.startswith("fail_")]
    C.print_table(table, [PROB, "episodes", "success", "ci_low", "ci_high", "lamps_failed", *C.INTERVENTIONS,
                          "manual_id_per_truss", "needed_search", *fails, "robot_time_mean_s"],
                  "lamp failures: one row per point (interventions per episode by kind; failures per 1,000 "
                  "episodes by cause; needed_search: share of episodes)")
    base = table.loc[table[PROB] == table[PROB].min(), "manual_id"].iloc[0]
    top = table.loc[table[PROB] == table[PROB].max(), "manual_id"].iloc[0]
    print(f"manual identifications per episode: {base:.4f} at {PROB} = {table[PROB].min():g}, "
          f"{top:.4f} at {table[PROB].max():g} ({top / base if base > 0 else np.inf:.0f}x)\n")
    by_lamps = workload_table(df, "lamps_failed")
    C.print_table(by_lamps, ["lamps_failed", "episodes", "success", *C.INTERVENTIONS, *[
        c for c in by_lamps.columns if c.startswith("fail_")]],
        "per number of failed lamps in the episode (both housings, 10 lamps; all points pooled)")

    x = C.axis_values(table, PROB)
    fig, (ax_i, ax_f) = C.figure(ncols=2)
    for kind, style in zip(C.INTERVENTIONS, ("-o", "-s", "-^", "-v", "-D", "-x", "-+")):
        y = table[kind].to_numpy(float)
        if np.any(y > 0):
            ax_i.plot(x, np.where(y > 0, y, np.nan), style, label=kind.replace("_", " "))
    ax_i.set_yscale("log")
    ax_i.set_xlabel("lamp failure probability (per lamp and episode)")
    ax_i.set_ylabel("operator interventions per episode")
    ax_i.set_title("Workload: the overlay takes over (paper §6)")
    ax_i.grid(True, which="both", alpha=0.3)
    ax_i.legend(fontsize=8)
    bottom = np.zeros(len(x))
    width = 0.6 * (np.min(np.diff(x)) if len(x) > 1 else 0.1)
    for col in fails:
        y = table[col].to_numpy(float)
        ax_f.bar(x, y, width, bottom=bottom, label=col[len("fail_"):-len("_per_1000")].replace("_", " "))
        bottom += y
    ax_f.set_xlabel("lamp failure probability (per lamp and episode)")
    ax_f.set_ylabel("failed episodes per 1,000")
    ax_f.set_title("Outcomes: failures by cause")
    ax_f.grid(True, axis="y", alpha=0.3)
    if fails:
        ax_f.legend(fontsize=8)
    fig.suptitle(C.caption(study, len(df)), fontsize=8)
    C.save(fig, args.out, "lamp_failures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
