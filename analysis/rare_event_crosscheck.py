"""Rare-event cross-check: subset simulation and cross-entropy against brute force, per install.

Reads three results directories of the same setting (a 0.25 in vee groove, five
installs): the plain run of ``studies/rare_event_crosscheck_brute.toml`` and the
``[rare_event]`` runs of ``studies/rare_event_crosscheck.toml`` (subset
simulation) and ``studies/rare_event_crosscheck_ce.toml`` (cross-entropy). Per
install it prints the brute-force failures, their rate and 95 % Clopper-Pearson
interval, and each method's estimate with its own 95 % interval, its episodes,
and whether the estimate lies inside the brute-force interval (the issue's
acceptance: at least 4 of 5 installs). It draws ``rare_event_crosscheck.png``:
the brute-force intervals as bands, the methods' estimates with their intervals,
on a log axis.

    python analysis/rare_event_crosscheck.py BRUTE_DIR SUBSET_DIR CE_DIR [--out DIR]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

import _common as C
from asal_batch.rare_event.result import clopper_pearson

#: Confidence of the brute-force interval (the methods' own intervals are 95 % too).
CONFIDENCE = 0.95


def brute_force(df: pd.DataFrame) -> pd.DataFrame:
    """Per install: episodes, failures, their rate and its Clopper-Pearson interval."""
    rows = []
    for install, g in df.groupby("install", sort=True):
        k, n = int((~g.success).sum()), len(g)
        lo, hi = clopper_pearson(k, n, CONFIDENCE)
        rows.append({"install": int(install), "scenario": g.scenario.iloc[0], "brute_episodes": n,
                     "brute_failures": k, "brute_p": k / n, "brute_low": lo, "brute_high": hi})
    return pd.DataFrame(rows)


def compare(brute: pd.DataFrame, methods: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """The brute-force table with, per method, its estimate, interval, episodes and verdicts.

    ``<m>_inside``: the estimate lies in the brute-force interval; ``<m>_overlap``: the
    two intervals overlap.
    """
    table = brute.copy()
    for name, fp in methods.items():
        fp = fp[fp.point == 0].set_index("install")
        est = table.install.map(fp.p_fail)
        table[f"{name}_p"] = est
        table[f"{name}_low"] = table.install.map(fp.ci_low)
        table[f"{name}_high"] = table.install.map(fp.ci_high)
        table[f"{name}_episodes"] = table.install.map(fp.episodes)
        table[f"{name}_reliable"] = table.install.map(fp.reliable if "reliable" in fp else pd.Series(True, fp.index))
        table[f"{name}_inside"] = (est >= table.brute_low) & (est <= table.brute_high)
        table[f"{name}_overlap"] = (table[f"{name}_low"] <= table.brute_high) & \
            (table[f"{name}_high"] >= table.brute_low)
    return table


def plot(table: pd.DataFrame, names: list[str], path: Path) -> None:
    """Brute-force bands and each method's estimate per install, log axis."""
    fig, ax = C.plt.subplots(figsize=(9.0, 3.8))
    x = np.arange(len(table))
    for i, r in table.iterrows():
        ax.fill_between([x[i] - 0.35, x[i] + 0.35], r.brute_low, r.brute_high, color="0.85",
                        label="brute force, 95 % CP interval" if i == 0 else None)
        ax.plot([x[i] - 0.35, x[i] + 0.35], [r.brute_p] * 2, color="0.4", lw=1)
    bottom = 0.2 * float(table.brute_low.min())
    for k, name in enumerate(names):
        p = table[f"{name}_p"].to_numpy(float)
        lo = np.maximum(table[f"{name}_low"].to_numpy(float), bottom)
        hi = table[f"{name}_high"].to_numpy(float)
        shown = p >= bottom  # an estimate orders of magnitude off is an arrow at the axis' foot
        xk = x + (k - (len(names) - 1) / 2) * 0.2
        ok = table[f"{name}_reliable"].to_numpy(bool) if f"{name}_reliable" in table else np.ones(len(p), bool)
        colour = f"C{k}"
        ax.errorbar(xk[shown], p[shown], yerr=np.vstack([p[shown] - lo[shown], hi[shown] - p[shown]]), fmt="none",
                    ecolor=colour, capsize=3)
        for sel, face, tag in ((ok, colour, ""), (~ok, "none", ", flagged not reliable")):
            m = sel & shown
            ax.scatter(xk[m], p[m], marker="os"[k % 2], facecolors=face, edgecolors=colour, zorder=3,
                       label=f"{name.replace('_', '-')} (95 % interval){tag}" if m.any() else None)
        off = ~shown
        if off.any():
            ax.scatter(xk[off], np.full(off.sum(), bottom * 1.15), marker="v", color=colour, zorder=3,
                       label=f"{name.replace('_', '-')} below the axis (down to {p[off].min():.0e})")
    ax.set_ylim(bottom, 1.0)
    ax.set_yscale("log")
    ax.set_xticks(x, [f"{r.install}\n{r.scenario}" for r in table.itertuples()])
    ax.set_xlabel("install")
    ax.set_ylabel("P(failure) per episode")
    ax.set_title("Rare-event estimates against brute force (0.25 in vee groove)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    C.plt.close(fig)


def main(argv=None) -> int:
    """Print the comparison and write the figure; returns the exit code."""
    args = C.parse_args(__doc__.splitlines()[0], argv, many=True)
    if len(args.results) != 3:
        raise SystemExit("pass three results directories: BRUTE_DIR SUBSET_DIR CE_DIR")
    brute_dir, *rare_dirs = (Path(r) for r in args.results)
    df, _, _ = C.load(brute_dir)
    methods = {}
    for d in rare_dirs:
        fp = pd.read_csv(d / "failure_probability.csv")
        methods[str(fp.method.iloc[0])] = fp
    table = compare(brute_force(df), methods)
    names = list(methods)
    cols = ["install", "scenario", "brute_episodes", "brute_failures", "brute_p", "brute_low", "brute_high"]
    for n in names:
        cols += [f"{n}_p", f"{n}_low", f"{n}_high", f"{n}_episodes", f"{n}_reliable", f"{n}_inside"]
    print(f"== rare-event estimates against brute force, per install ({int(CONFIDENCE * 100)} % intervals; "
          "*_inside: the estimate lies in the brute-force interval)")
    with pd.option_context("display.width", 250, "display.max_columns", 50):
        print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print()
    for n in names:
        print(f"{n}: estimate inside the brute-force interval at {int(table[f'{n}_inside'].sum())} of "
              f"{len(table)} installs, intervals overlapping at {int(table[f'{n}_overlap'].sum())}, "
              f"flagged not reliable at {int((~table[f'{n}_reliable'].astype(bool)).sum())}; "
              f"{int(table[f'{n}_episodes'].sum())} episodes against {int(table.brute_episodes.sum())}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "rare_event_crosscheck.png"
    plot(table, names, path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
