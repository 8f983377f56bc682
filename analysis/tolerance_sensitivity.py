"""Tolerance sensitivity: success as each axis's capture hardware shrinks and grows (paper §3).

Reads one or more runs of ``studies/tolerance_sensitivity_{x,y,z}.toml``, each
sweeping the hardware that sets one axis of the receptacle capture zone
(``finger_chamfer_in`` X, ``vee_groove_width_in`` Y, ``finger_tip_clearance_in``
Z) with the rest at the paper's; pass all three to see them side by side. The
zone is the contact physics' (``asal_batch.plants.capture_table``: the C engine's
boundary table of the point's geometry, cached on disk), not a typed margin.
Prints, per axis, one row per hardware value with

* ``zone_in``: the zone's half-width on that axis [in] (the smaller of its two
  sides; ``zone_pos_in`` / ``zone_neg_in`` when they differ), measured;
* the success with its 95 % Wilson interval, the misses on that axis
  (``capture_miss_<axis>``) and all failures;
* ``ls_capture_mean`` / ``_p01``: the mean and 1st percentile of the normalised
  capture margin left at the closes (1 at the nominal grasp, 0 on the zone's
  boundary; episodes that closed no finger pair skipped);
* ``predicted_success``: 1 - the share of the point's episodes whose capture
  error at a close lies beyond the zone's half-width on that axis (its own side):
  the success the axis's zone alone would leave, the other axes, the other
  checks and the operator's assists aside;

then the smallest hardware value from which success stays at 99 % or more, and
how much of the zone the guidance consumes at the paper's hardware (percentiles
of |capture error| / the physics' half-width there), and draws

* ``tolerance_success.png``: success % (95 % Wilson interval) against the
  axis's zone half-width, the hardware value on the top axis, one panel per axis,
  with the prediction, the paper's zone and the largest |capture error| at the
  paper's hardware;
* ``tolerance_margin_consumed.png``: the complementary CDF of |capture error| as
  a fraction of the physics' half-width at the paper's hardware, per axis.

    python analysis/tolerance_sensitivity.py results/tolerance_sensitivity_x \\
        results/tolerance_sensitivity_y results/tolerance_sensitivity_z [--out DIR]
"""

from __future__ import annotations

import dataclasses
import sys

import _common as C
import numpy as np
import pandas as pd

from asal_batch.episode import EpisodeConfig
from asal_batch.plants.capture_table import axis_half_widths, boundary_table

#: The hardware key that sets each axis of the capture zone (paper §3).
FACTOR = {"x": "finger_chamfer_in", "y": "vee_groove_width_in", "z": "finger_tip_clearance_in"}
#: What it is, for labels.
HARDWARE = {"x": "finger chamfer", "y": "vee groove width", "z": "finger tip clearance"}
#: The paper's hardware: the EpisodeConfig defaults.
PAPER_HARDWARE = {axis: getattr(EpisodeConfig(), key) for axis, key in FACTOR.items()}
#: Success level of the "smallest hardware" line.
LEVEL = 0.99
#: Percentiles of the margin-consumed section.
QUANTILES = (0.5, 0.95, 0.99, 0.997, 1.0)


def study_axis(points: list[dict], where: str) -> str:
    """The axis whose hardware a study sweeps (exactly one of them)."""
    axes = [a for a in C.AXES if FACTOR[a] in C.factors(points)]
    if len(axes) != 1:
        print(f"tolerance_sensitivity.py: error: {where} must sweep exactly one of "
              f"{', '.join(FACTOR.values())}; its factors: {', '.join(C.factors(points)) or 'none'}",
              file=sys.stderr)
        raise SystemExit(2)
    return axes[0]


def zone_half_widths(cfg: EpisodeConfig) -> np.ndarray:
    """Half-widths (3, 2) [in] of the physics' capture zone (X, Y, Z; sides +, -)."""
    return axis_half_widths(boundary_table(cfg.capture_geometry()))


def signed_errors(df: pd.DataFrame, axis: str) -> np.ndarray:
    """Capture error (B, 2) [in] of each end along ``axis``, NaN where that end closed nothing.

    An end without a receptacle is NaN in the table; an end whose pair never closed
    keeps the grasp state's initial zeros (all three axes exactly 0).
    """
    out = []
    for side in "lr":
        e = df[[f"capture_err_{a}_{side}_in" for a in C.AXES]].to_numpy(float)
        closed = np.isfinite(e).all(axis=1) & (e != 0).any(axis=1)
        out.append(np.where(closed, df[f"capture_err_{axis}_{side}_in"].to_numpy(float), np.nan))
    return np.stack(out, axis=1)


def beyond_zone(err: np.ndarray, hw: np.ndarray) -> np.ndarray:
    """Episodes (B,) with a closed end beyond the half-width ``hw`` = (+, -) [in] of its side."""
    with np.errstate(invalid="ignore"):
        return ((err > hw[0]) | (err < -hw[1])).any(axis=1)


def abs_errors(df: pd.DataFrame, axis: str) -> np.ndarray:
    """Largest |capture error| [in] over the closed ends of each episode that closed one."""
    err = np.abs(signed_errors(df, axis))
    keep = np.isfinite(err).any(axis=1)
    return np.nanmax(err[keep], axis=1)


def axis_table(df: pd.DataFrame, study, points: list[dict], axis: str) -> pd.DataFrame:
    """Per-hardware-value table of one axis (sorted by the hardware value)."""
    factor, i = FACTOR[axis], C.AXES.index(axis)
    table = C.point_table(df, points).sort_values(factor).reset_index(drop=True)
    zones = [zone_half_widths(dataclasses.replace(study.config, **points[int(p)]))[i] for p in table.point]
    table["zone_pos_in"] = [z[0] for z in zones]
    table["zone_neg_in"] = [z[1] for z in zones]
    table["zone_in"] = np.minimum(table.zone_pos_in, table.zone_neg_in)
    rows = {p: g for p, g in df.groupby("point")}
    table["miss_" + axis] = [int((rows[p].failure == f"capture_miss_{axis}").sum()) for p in table.point]
    table["ls_capture_mean"] = [float(rows[p].ls_capture.mean()) for p in table.point]
    table["ls_capture_p01"] = [float(rows[p].ls_capture.quantile(0.01)) for p in table.point]
    table["predicted_success"] = [
        1.0 - float(beyond_zone(signed_errors(rows[p], axis), np.array([zp, zn])).mean())
        for p, zp, zn in zip(table.point, table.zone_pos_in, table.zone_neg_in)]
    table["abs_err_max_in"] = [float(abs_errors(rows[p], axis).max()) for p in table.point]
    return table


def paper_row(table: pd.DataFrame, axis: str) -> pd.Series:
    """The row run at the paper's hardware (or the nearest value run)."""
    return table.loc[(table[FACTOR[axis]] - PAPER_HARDWARE[axis]).abs().idxmin()]


def smallest_hardware(table: pd.DataFrame, axis: str, level: float) -> str:
    """The smallest hardware value run from which every larger one succeeds at ``level`` or more."""
    ok = (table.success >= level).to_numpy()[::-1]  # largest value first
    n = len(ok) if ok.all() else int(np.argmin(ok))  # values from the largest down that all pass
    if n == 0:
        return "none of the values run"
    row = table.iloc[len(table) - n]
    first = " (the smallest run)" if n == len(table) else ""
    return f"{row[FACTOR[axis]]:g} in{first}, a +/-{row.zone_in:.3f} in zone"


def linear_map(xp: np.ndarray, fp: np.ndarray):
    """Piecewise-linear map xp -> fp (increasing), extended linearly past both ends."""
    xp, fp = np.asarray(xp, float), np.asarray(fp, float)

    def f(x):
        x = np.asarray(x, float)
        y = np.interp(x, xp, fp)
        lo, hi = (fp[1] - fp[0]) / (xp[1] - xp[0]), (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
        return np.where(x < xp[0], fp[0] + lo * (x - xp[0]), np.where(x > xp[-1], fp[-1] + hi * (x - xp[-1]), y))
    return f


def main(argv=None) -> int:
    """Print the tables and write the figures; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv, many=True)
    runs = {}
    for results in args.results:
        df, study, points = C.load(results)
        axis = study_axis(points, results)
        if axis in runs:
            print(f"tolerance_sensitivity.py: error: two results directories sweep the {axis.upper()} hardware "
                  f"({FACTOR[axis]})", file=sys.stderr)
            return 2
        table = axis_table(df, study, points, axis)
        paper = paper_row(table, axis)
        runs[axis] = (df, study, table, paper)
        cols = [FACTOR[axis], "zone_in", "episodes", "success", "ci_low", "ci_high", "predicted_success",
                f"miss_{axis}", "ls_capture_mean", "ls_capture_p01", "failures"]
        if not np.allclose(table.zone_pos_in, table.zone_neg_in, atol=0.005):
            cols[2:2] = ["zone_pos_in", "zone_neg_in"]
        C.print_table(table, cols,
                      f"{axis.upper()}: {HARDWARE[axis]} ({results}); zone_in = the physics' {axis.upper()} "
                      f"half-width [in]; predicted_success = share of episodes with |capture error "
                      f"{axis.upper()}| within it; ls_capture = normalised capture margin left (1 nominal, "
                      "0 on the boundary)")
        print(f"smallest {HARDWARE[axis]} from which success stays at {100 * LEVEL:.0f} % or more: "
              f"{smallest_hardware(table, axis, LEVEL)} (paper: {PAPER_HARDWARE[axis]:g} in, "
              f"+/-{paper.zone_in:.3f} in; paper §3 quotes +/-{C.PAPER_MARGIN_IN[axis]} in)")
        print()

    print("== margin consumed at the paper's hardware: |capture error| / the physics' half-width there, per axis")
    for axis, (df, _, table, paper) in runs.items():
        err = abs_errors(df[df.point == paper.point], axis)
        q = np.quantile(err, QUANTILES)
        shown = ", ".join(f"{'max' if p == 1 else 'median' if p == 0.5 else f'p{100 * p:g}'} "
                          f"{v:.3f} in ({100 * v / paper.zone_in:.0f} %)" for p, v in zip(QUANTILES, q))
        print(f"  {axis.upper()} ({HARDWARE[axis]} {paper[FACTOR[axis]]:g} in, +/-{paper.zone_in:.3f} in; paper §3 "
              f"+/-{C.PAPER_MARGIN_IN[axis]} in): {shown}; {len(err)} episodes that closed")
    print()

    first = next(iter(runs.values()))
    n_all = sum(len(r[0]) for r in runs.values())
    sub = (f"{', '.join(r[1].name for r in runs.values())}\ninstalls {first[1].installs}, "
           f"{first[1].episodes} episodes per install and point ({n_all} in all)")
    fig, axes = C.figure(ncols=len(runs), width=4.6, height=4.6)
    # One success scale for every panel, so that the panels compare the axes.
    low = min(min(t.ci_low.min(), t.predicted_success.min()) for _, _, t, _ in runs.values())
    for ax, (axis, (df, _, table, paper)) in zip(axes, runs.items()):
        x = table.zone_in.to_numpy(float)
        colour = C.AXIS_COLOURS[axis]
        pad = 0.06 * (x.max() - x.min())
        ax.set_xlim(x.min() - pad, x.max() + pad)
        C.success_errorbar(ax, x, table, color=colour, label="measured")
        ax.plot(x, 100 * table.predicted_success, "k--", lw=1, label="|capture error| within zone")
        ax.axvline(C.PAPER_MARGIN_IN[axis], color="k", lw=1, ls=":", label=f"paper §3: +/-{C.PAPER_MARGIN_IN[axis]} in")
        emax = float(abs_errors(df[df.point == paper.point], axis).max())
        if emax >= x.min() - pad:
            ax.axvline(emax, color=colour, lw=1, ls="-.", alpha=0.7,
                       label=f"largest |error| at paper hardware: {emax:.2f} in")
        else:  # far left of the smallest zone run: say so rather than stretch the panel
            ax.plot([], [], color=colour, lw=1, ls="-.", alpha=0.7,
                    label=f"largest |error| at paper hardware: {emax:.2f} in (off the panel, left)")
        ax.plot([paper.zone_in], [100 * paper.success], marker="*", ms=13, color=colour, mec="k", ls="none",
                label=f"paper hardware ({PAPER_HARDWARE[axis]:g} in)")
        ax.set_xlim(x.min() - pad, x.max() + pad)
        ax.set_ylim(max(0.0, 100 * low - 2), 100.5)
        ax.set_ylabel("success % (95 % Wilson interval)")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel(f"{axis.upper()} capture zone half-width [in] (contact physics)")
        hw = table[FACTOR[axis]].to_numpy(float)
        top = ax.secondary_xaxis("top", functions=(linear_map(x, hw), linear_map(hw, x)))
        top.set_xlabel(f"{HARDWARE[axis]} [in]", fontsize=8)
        top.tick_params(labelsize=7)
        ax.set_title(f"{axis.upper()}: {HARDWARE[axis]}", fontsize=10)
        ax.legend(fontsize=6.5, loc="lower right")
    fig.suptitle("Success vs the capture hardware, one axis at a time\n" + sub, fontsize=9)
    C.save(fig, args.out, "tolerance_success")

    fig, (ax,) = C.figure()
    for axis, (df, _, table, paper) in runs.items():
        frac = np.sort(abs_errors(df[df.point == paper.point], axis)) / paper.zone_in
        exceed = 1.0 - np.arange(1, len(frac) + 1) / len(frac)
        ax.step(100 * frac, np.maximum(exceed, 0.5 / len(frac)), where="post", color=C.AXIS_COLOURS[axis],
                label=f"{axis.upper()}: {HARDWARE[axis]} {paper[FACTOR[axis]]:g} in, zone +/-{paper.zone_in:.3f} in")
    ax.axvline(100, color="k", lw=1, ls=":")
    ax.set_yscale("log")
    ax.set_xlim(left=0)
    ax.set_xlabel("|capture error| as % of the physics' zone half-width at the paper's hardware")
    ax.set_ylabel("fraction of episodes exceeding")
    ax.set_title("Capture zone consumed by the guidance (paper hardware)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.suptitle(sub, fontsize=8)
    C.save(fig, args.out, "tolerance_margin_consumed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
