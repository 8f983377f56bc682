"""What a run's outcome table says: success rates, failure causes, operator load, time.

:func:`summary_tables` reduces the episode table of
:func:`asal_batch.runner.run_episodes` to a few small DataFrames;
:func:`summarize` prints them as the text ``asal-batch run`` shows and writes to
``summary.md``. Rates carry 95 % Wilson score intervals: with the near-100 %
success rates the paper reports (§8), the plain normal interval would reach past
100 % or shrink to zero width.

Whole-truss results treat one episode of each install as one assembly of the
truss. P(all installs succeed) is the product of the per-install rates. Its
interval is the Lindstrom-Madden interval: the Wilson interval of a single
"component" tested ``n_min`` times (the fewest episodes of any install) with
``n_min * P`` successes. A parametric bootstrap over installs and the delta method
on log P both give an interval of width zero when every install succeeds in every
episode, which is exactly the paper's result, so they would claim a certainty the
run does not have; Lindstrom-Madden gives, for 100 out of 100 episodes per install,
[96.3 %, 100 %], as a single install with 100 successes out of 100 would.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch.guidance.failure import FAILURE_MESSAGES

#: Two-sided 95 % normal quantile.
Z95 = 1.959963984540054
#: Scenario rows in the paper's order of difficulty (§2, §5.2); others follow, sorted.
SCENARIO_ORDER = ("single", "direct", "greater", "less")
#: Intervention kinds, as the outcome table's ``interventions_<kind>`` columns.
INTERVENTIONS = ("confirm", "manual_id", "assist", "abort")
#: Columns the summary needs from the outcome table.
REQUIRED_COLUMNS = ("install", "scenario", "success", "failure", "robot_time_s", "approach_steps",
                    "search_steps") + tuple(f"interventions_{k}" for k in INTERVENTIONS)
#: Installs of the whole truss (paper §1: 102 struts).
TRUSS_INSTALLS = C.N_STRUTS
#: Installs listed as the weakest, when some fail.
N_WEAKEST = 5
TRUSS_METHOD = ("Lindstrom-Madden: Wilson interval on n_min trials with n_min x P successes, "
                "n_min = fewest episodes of any install")


def wilson_interval(successes, n, z: float = Z95):
    """Wilson score interval of a binomial proportion.

    Args:
        successes: Successes (may be fractional, as in the Lindstrom-Madden use).
        n: Trials; where it is 0 the bounds are NaN.
        z: Normal quantile (1.96 for 95 %).

    Returns:
        ``(low, high)`` as fractions (arrays when the inputs are arrays).
    """
    k = np.asarray(successes, float)
    n = np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1.0 + z * z / n
        centre = (p + z * z / (2 * n)) / denom
        half = z / denom * np.sqrt(np.maximum(p * (1 - p) / n + z * z / (4 * n * n), 0.0))
        lo, hi = np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)
    # At p = 0 or 1 the bound is exactly 0 or 1; rounding leaves it a hair off.
    lo = np.where(k <= 0, 0.0, lo)
    hi = np.where(k >= n, 1.0, hi)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def _failure_messages() -> dict[str, str]:
    # The outcome table holds the failure names in lower case.
    return {f.name.lower(): msg for f, msg in FAILURE_MESSAGES.items()}


def _scenarios(df: pd.DataFrame) -> list[str]:
    present = set(df["scenario"])
    return [s for s in SCENARIO_ORDER if s in present] + sorted(present - set(SCENARIO_ORDER))


def _check(df: pd.DataFrame) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"the outcome table lacks column(s) {', '.join(missing)}")
    if len(df) == 0:
        raise ValueError("the outcome table has no episodes")


def _outcome_row(g: pd.DataFrame) -> dict:
    n = len(g)
    k = int(g["success"].sum())
    lo, hi = wilson_interval(k, n)
    row = {"installs": g["install"].nunique(), "episodes": n, "successes": k,
           "success_pct": 100.0 * k / n, "ci_low_pct": 100.0 * lo, "ci_high_pct": 100.0 * hi}
    total = 0.0
    for kind in INTERVENTIONS:
        m = float(g[f"interventions_{kind}"].mean())
        row[f"{kind}_per_episode"] = m
        total += m
    row["interventions_per_episode"] = total
    row["robot_time_mean_s"] = float(g["robot_time_s"].mean())
    row["robot_time_p95_s"] = float(np.percentile(g["robot_time_s"], 95))
    row["approach_steps_mean"] = float(g["approach_steps"].mean())
    row["search_steps_mean"] = float(g["search_steps"].mean())
    return row


def summary_tables(df: pd.DataFrame, truss_installs: int = TRUSS_INSTALLS) -> dict[str, pd.DataFrame]:
    """The summary of an outcome table as DataFrames.

    Args:
        df: One row per episode (:func:`asal_batch.runner.run_episodes`).
        truss_installs: Installs of the whole truss; the ``"truss"`` table is only
            made when every install 1..truss_installs is in ``df``.

    Returns:
        ``"outcomes"``: one row per scenario and ``"all"``: installs, episodes,
        successes, success rate and its 95 % Wilson interval (%), interventions per
        episode of each kind and in total, mean and 95th-percentile robot time (s),
        mean approach and search steps.
        ``"failures"``: one row per failure cause that occurred, its count in each
        scenario and in all, and its description (empty table when none failed).
        ``"installs"``: one row per install: scenario, episodes, success rate (%)
        and its Wilson interval, interventions per episode.
        ``"truss"`` (only for a complete truss): one row with P(all installs
        succeed) and its interval (fractions), the method, the expected
        interventions per truss of each kind and in total, and the robot time
        per truss (h).

    Raises:
        ValueError: When a needed column is missing or the table is empty.
    """
    _check(df)
    scenarios = _scenarios(df)
    rows = {s: _outcome_row(df[df["scenario"] == s]) for s in scenarios}
    rows["all"] = _outcome_row(df)
    outcomes = pd.DataFrame.from_dict(rows, orient="index")
    outcomes.index.name = "scenario"

    messages = _failure_messages()
    failed = df[~df["success"].astype(bool)]
    counts = pd.crosstab(failed["failure"], failed["scenario"]) if len(failed) else pd.DataFrame()
    failures = pd.DataFrame(index=pd.Index(sorted(set(failed["failure"])), name="failure"))
    for s in scenarios:
        failures[s] = counts[s] if s in counts.columns else 0
    failures["all"] = failures[scenarios].sum(axis=1) if len(failures) else pd.Series(dtype=int)
    failures = failures.fillna(0).astype(int)
    failures["message"] = [messages.get(f, "") for f in failures.index]
    failures = failures.sort_values("all", ascending=False, kind="stable")

    per = df.groupby("install", sort=True)
    n_i = per.size()
    k_i = per["success"].sum().astype(int)
    lo, hi = wilson_interval(k_i.values, n_i.values)
    inter = sum(per[f"interventions_{kind}"].mean() for kind in INTERVENTIONS)
    installs = pd.DataFrame({"scenario": per["scenario"].first(), "episodes": n_i, "successes": k_i,
                             "success_pct": 100.0 * k_i / n_i, "ci_low_pct": 100.0 * lo,
                             "ci_high_pct": 100.0 * hi, "interventions_per_episode": inter})

    tables = {"outcomes": outcomes, "failures": failures, "installs": installs}
    if set(n_i.index) == set(range(1, truss_installs + 1)):
        rate = k_i / n_i
        p_all = float(np.prod(rate.values))
        n_min = int(n_i.min())
        lo, hi = wilson_interval(n_min * p_all, n_min)
        truss = {"installs": truss_installs, "episodes_per_install_min": n_min, "p_all": p_all,
                 "ci_low": lo, "ci_high": hi, "method": TRUSS_METHOD}
        total = 0.0
        for kind in INTERVENTIONS:
            v = float(per[f"interventions_{kind}"].mean().sum())
            truss[f"{kind}_per_truss"] = v
            total += v
        truss["interventions_per_truss"] = total
        truss["robot_time_per_truss_h"] = float(per["robot_time_s"].mean().sum()) / 3600.0
        tables["truss"] = pd.DataFrame([truss])
    return tables


def _pct(v: float) -> str:
    return f"{v:.1f}"


def summarize(df: pd.DataFrame, truss_installs: int = TRUSS_INSTALLS) -> str:
    """The summary of an outcome table as text (what ``asal-batch run`` prints).

    Args:
        df: One row per episode (:func:`asal_batch.runner.run_episodes`).
        truss_installs: Installs of the whole truss (see :func:`summary_tables`).

    Returns:
        Lines of plain text: outcomes per scenario and overall, failure causes, the
        weakest installs when some fail, and the whole-truss block when every
        install of the truss is in the run.
    """
    t = summary_tables(df, truss_installs)
    o = t["outcomes"]
    lines = [f"{int(o.loc['all', 'episodes'])} episodes of {int(o.loc['all', 'installs'])} installs", ""]

    lines.append("success rate by scenario (95 % Wilson interval), interventions per episode, "
                 "robot time [s], mean steps:")
    view = pd.DataFrame({
        "installs": o["installs"].astype(int),
        "episodes": o["episodes"].astype(int),
        "success %": o["success_pct"].map(_pct),
        "95 % CI": [f"[{_pct(a)}, {_pct(b)}]" for a, b in zip(o["ci_low_pct"], o["ci_high_pct"])],
        "confirm": o["confirm_per_episode"].map("{:.3f}".format),
        "manual id": o["manual_id_per_episode"].map("{:.3f}".format),
        "assist": o["assist_per_episode"].map("{:.3f}".format),
        "abort": o["abort_per_episode"].map("{:.3f}".format),
        "time mean": o["robot_time_mean_s"].map("{:.1f}".format),
        "time p95": o["robot_time_p95_s"].map("{:.1f}".format),
        "approach": o["approach_steps_mean"].map("{:.2f}".format),
        "search": o["search_steps_mean"].map("{:.2f}".format),
    }, index=o.index)
    lines += view.reset_index().to_string(index=False).splitlines()
    lines.append("")

    f = t["failures"]
    if len(f) == 0:
        lines.append("failure causes: none (every episode installed its strut)")
    else:
        lines.append("failure causes (episodes):")
        # Left-aligned descriptions read as text; pandas right-aligns by default.
        width = max(len(m) for m in f["message"])
        lines += f.reset_index().to_string(index=False, formatters={"message": lambda m: f"{m:<{width}}"}
                                           ).splitlines()
        ins = t["installs"]
        weak = ins[ins["successes"] < ins["episodes"]].sort_values(["success_pct", "episodes"],
                                                                 ascending=[True, False]).head(N_WEAKEST)
        lines.append("")
        lines.append(f"weakest installs ({min(N_WEAKEST, len(weak))} of {len(ins[ins.successes < ins.episodes])} "
                     f"with failures):")
        for number, r in weak.iterrows():
            lines.append(f"  install {number} ({r.scenario}): {r.successes}/{r.episodes} = "
                         f"{_pct(r.success_pct)} % [{_pct(r.ci_low_pct)}, {_pct(r.ci_high_pct)}]")

    if "truss" in t:
        r = t["truss"].iloc[0]
        lines += [
            "",
            f"whole truss (one episode of each of the {int(r.installs)} installs = one assembly):",
            f"  P(all {int(r.installs)} installs succeed) = product of per-install success rates = "
            f"{100 * r.p_all:.1f} %",
            f"    95 % interval [{100 * r.ci_low:.1f} %, {100 * r.ci_high:.1f} %] ({r.method})",
            f"  expected operator interventions per truss: {r.interventions_per_truss:.2f} "
            f"(confirm {r.confirm_per_truss:.2f}, manual id {r.manual_id_per_truss:.2f}, "
            f"assist {r.assist_per_truss:.2f}, abort {r.abort_per_truss:.2f})",
            f"  expected robot time per truss: {r.robot_time_per_truss_h:.2f} h",
        ]
    return "\n".join(lines) + "\n"


def sweep_summary(df: pd.DataFrame, points: list[dict]) -> str:
    """The summary of a run: :func:`summarize` for one point; per point for a sweep.

    A sweep gets a table of the points first (overrides, episodes, success rate with
    its Wilson interval), then the full summary of each point under its heading.

    Args:
        df: The outcome table of the run (with its ``point`` column).
        points: Point index -> the EpisodeConfig fields it overrides
            (:meth:`~asal_batch.study.config.Study.points`).

    Returns:
        The text ``asal-batch run`` prints and writes to ``summary.md``.
    """
    if len(points) == 1:
        return summarize(df)
    rows, blocks = [], []
    for i, over in enumerate(points):
        g = df[df["point"] == i]
        desc = ", ".join(f"{k}={v!r}" for k, v in over.items())
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        rows.append(f"{i:>5}  {n:>8}  {100 * k / n:>8.1f}  [{100 * lo:5.1f}, {100 * hi:5.1f}]  {desc}")
        blocks.append(f"== point {i}: {desc} ==\n{summarize(g.reset_index(drop=True))}")
    head = f"{'point':>5}  {'episodes':>8}  {'success%':>8}  {'95% CI':>14}  overrides"
    return "\n".join([f"study points: {len(points)}", head, *rows, ""]) + "\n" + "\n".join(blocks)
