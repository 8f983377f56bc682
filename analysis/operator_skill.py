"""Operator skill study: outcomes and workload against the operator's errors (paper §6, §7).

Reads a run of ``studies/operator_skill.toml`` (factors ``operator_overlay_px``,
``operator_assist_success``, ``operator_assist_residual_in``,
``operator_confirm_catch``). Prints one row per point (success with its 95 % Wilson
interval, failure causes, interventions per episode by kind, robot time), then the
same pooled over the confirmation catch and over everything but the overlay error,
and draws ``operator_skill.png``:

* success % against the overlay's pixel error, one line per assistance setting
  (pooled over the confirmation catch);
* interventions per episode by kind (manual identification, assistance, abort,
  confirmation) against the overlay error;
* mean robot time per install against the overlay error, per assistance setting.

    python analysis/operator_skill.py results/operator_skill [--out DIR]
"""

from __future__ import annotations

import _common as C
import numpy as np
import pandas as pd

from asal_batch.study.summary import INTERVENTIONS

PX = "operator_overlay_px"
OK = "operator_assist_success"
RES = "operator_assist_residual_in"
CATCH = "operator_confirm_catch"
FACTORS = (PX, OK, RES, CATCH)
#: The EpisodeConfig default of the overlay error [px] (constants.OPERATOR_OVERLAY_PX).
DEFAULT_PX = 2.0


def grouped(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Outcome rows (``_common.outcome_row``) and interventions by kind, per group."""
    rows = []
    for key, g in df.groupby(by, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        row = {**dict(zip(by, key)), **C.outcome_row(g)}
        row["attempts"] = float(g["attempts"].mean())
        rows.append(row)
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    """Print the tables and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    df, study, points = C.load(args.results)
    C.require_factors(points, {PX}, "operator_skill.py")
    fac = [f for f in FACTORS if f in C.factors(points)]
    cols = ["episodes", "success", "ci_low", "ci_high", "failures", *INTERVENTIONS, "attempts", "robot_time_mean_s"]
    C.print_table(grouped(df, ["point", *fac]), ["point", *fac, *cols],
                  "operator skill: one row per point (interventions per episode by kind)")
    assist = [f for f in (OK, RES) if f in fac]
    C.print_table(grouped(df, [PX, *assist]), [PX, *assist, *cols],
                  "pooled over the confirmation catch")
    if CATCH in fac:
        C.print_table(grouped(df, [CATCH]), [CATCH, *cols], "pooled over everything but the confirmation catch")

    pooled = grouped(df, [PX, *assist])
    fig, (ax_s, ax_i, ax_t) = C.figure(ncols=3, width=5.0)
    settings = pooled.groupby(assist, sort=True) if assist else [((), pooled)]
    for key, g in settings:
        key = key if isinstance(key, tuple) else (key,)
        label = ", ".join(f"{'assist ok' if k == OK else 'residual'} {v:g}{' in' if k == RES else ''}"
                          for k, v in zip(assist, key)) or "all"
        x = g[PX].to_numpy(float)
        C.success_errorbar(ax_s, x, g, label=label)
        ax_t.plot(x, g["robot_time_mean_s"], "-o", label=label)
    C.success_axis(ax_s, pooled)
    ax_s.set_xlabel("overlay error [px per image axis]")
    ax_s.set_title("Success")
    ax_s.legend(fontsize=7, loc="lower left")
    by_px = grouped(df, [PX])
    x = by_px[PX].to_numpy(float)
    for kind, marker in zip(INTERVENTIONS, "osd^v"):
        ax_i.plot(x, by_px[kind], f"-{marker}", label=kind.replace("_", " "))
    ax_i.set_xlabel("overlay error [px per image axis]")
    ax_i.set_ylabel("interventions per episode")
    ax_i.set_title("Operator workload (pooled over the other factors)")
    ax_i.grid(True, alpha=0.3)
    ax_i.legend(fontsize=7)
    ax_t.set_xlabel("overlay error [px per image axis]")
    ax_t.set_ylabel("mean robot time per install [s]")
    ax_t.set_title("Robot time")
    ax_t.grid(True, alpha=0.3)
    ax_t.legend(fontsize=7)
    for ax in (ax_s, ax_i, ax_t):
        ax.axvline(DEFAULT_PX, color="k", lw=1, ls=":")
    title = f"Operator errors (paper §6, §7); dotted: the default {DEFAULT_PX:g} px\n"
    fig.suptitle(title + C.caption(study, len(df)), fontsize=9)
    C.save(fig, args.out, "operator_skill")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
