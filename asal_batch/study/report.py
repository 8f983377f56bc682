"""``asal-batch report RESULTS_DIR``: the tables, figures and paper comparison of a study run.

A run (``asal-batch run STUDY.toml --out DIR``) leaves its outcome table in DIR;
:func:`build_report` turns it into ``DIR/report/`` (or ``--out``)::

    report.md                 # every table below, the figures linked, how to load the data
    tables/<name>.csv, .md    # success per point (95 % Wilson intervals), per point and
                              # scenario, per install, failure causes, interventions, robot
                              # time, capture-margin consumption, whole truss, paper
                              # comparison, sensitivity indices
    figures/<name>.png|svg    # success against each swept factor, heatmaps of two-factor
                              # grids, capture errors against the capture zones, success
                              # per scenario, whole truss, sensitivity indices

Rates and intervals come from :mod:`asal_batch.study.summary` (the same numbers
``summary.md`` prints), computed per study point; sweep factors and each point's
configuration from the resolved ``study.toml`` beside the results; sensitivity
indices from :mod:`asal_batch.study.sensitivity`.

Capture errors are the receptacle position relative to the finger centre at the
moment each finger pair closed, per tool axis (``capture_err_{x,y,z}_{l,r}_in``).
Their 99.7th percentile is the tail bound compared with the capture zone: for a
normal error it is the 3-sigma bound, the usual allowance of a tolerance stack;
with fewer than about 333 captures in a group it is close to the group's maximum.

Figures are drawn on :class:`matplotlib.figure.Figure` objects, which render
through the Agg canvas without pyplot: the report changes no global matplotlib
state and needs no display.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch.study import sensitivity as sens
from asal_batch.study.store import StoreError, load_results, read_manifest
from asal_batch.tables import markdown_table
from asal_batch.study.summary import (
    INTERVENTIONS,
    SCENARIO_ORDER,
    TRUSS_INSTALLS,
    summary_tables,
    wilson_interval,
)

#: Figure formats ``--format`` accepts.
FORMATS = ("png", "svg")
#: Tool axes of the capture errors.
AXES = ("x", "y", "z")
#: The paper's capture zones, per side [in] (paper §3).
PAPER_MARGIN_IN = {"x": C.CAPTURE_MARGIN_X_IN, "y": C.CAPTURE_MARGIN_Y_IN, "z": C.CAPTURE_MARGIN_Z_IN}
#: Percentile of |capture error| compared with the capture zone (3 sigma of a normal error).
CAPTURE_PERCENTILE = 99.7
#: Installs listed in report.md as the weakest (the CSV lists all).
N_WEAKEST = 10
#: Most series (or bars per group) in one figure before the points are pooled instead.
MAX_SERIES = 8
#: Most factor pairs drawn as heatmaps (a grid of k factors has k(k-1)/2 pairs).
MAX_HEATMAPS = 10
#: Point-level outputs whose sensitivity to the factors is estimated.
SENSITIVITY_OUTPUTS = ("success_pct", "interventions_per_episode", "robot_time_mean_s",
                       "max_err_x_in", "max_err_y_in", "max_err_z_in", "p997_err_y_over_margin")
#: Most outputs drawn in the sensitivity chart (the table has them all).
MAX_SENSITIVITY_PANELS = 6
#: Failures of the grasp stage that mean the receptacle was not captured (paper §8).
CAPTURE_FAILURES = ("capture_miss_x", "capture_miss_y", "capture_miss_z", "aborted_by_operator")
#: choice: "consistently falling within +/-0.25 in" (paper §3) read as at least this
#: share of the translation estimates on each axis.
TRANSLATION_CONSISTENT_SHARE = 0.95
#: choice: angles "far exceed the expected bounds ... almost random" (paper §3) read
#: as more than half of the angle estimates more than 5 deg off.
ANGLES_UNUSABLE_SHARE = 0.5
#: choice: "variable intensity lighting solves the problem" (paper §7) read as at
#: most this share of in-view images failing identification below 8 in.
CLOSE_ID_FAIL_SOLVED_SHARE = 0.01
#: Fixed light levels at least this bright illuminate the target at 12 in (the
#: EpisodeConfig default level, paper §7), so they are the ones the paper says
#: saturate the CCD at 5.75 in.
BRIGHT_FIXED_INTENSITY = 1.0
NA = "n/a in this run"


# ----------------------------------------------------------------------------- loading

@dataclasses.dataclass
class RunData:
    """A results directory read for the report.

    Attributes:
        root: The results directory.
        df: The outcome table (:func:`asal_batch.study.store.load_results`).
        manifest: The run's manifest.
        name: Study name.
        description: Study description ("" when unknown).
        method: Sweep method, or ``None`` for a single point (or an unknown study).
        factors: Swept EpisodeConfig fields, in file order.
        levels: Grid values of each factor in file order (empty for sampled sweeps).
        points: Point index -> the overrides of that point (only points with rows).
        configs: Point index -> its EpisodeConfig (empty when study.toml is unknown).
        notes: What the reader of the report should know about the data.
    """

    root: Path
    df: pd.DataFrame
    manifest: dict
    name: str
    description: str
    method: str | None
    factors: list[str]
    levels: dict[str, tuple]
    points: dict[int, dict]
    configs: dict[int, Any]
    notes: list[str]

    @property
    def multi_factor(self) -> bool:
        """A sweep the sensitivity indices apply to: sampled, or a grid of >= 2 factors."""
        if self.method is None or not self.factors:
            return False
        return self.method != "grid" or len(self.factors) >= 2

    def margin(self, point: int, axis: str) -> float:
        """The capture margin [in] of ``axis`` at ``point`` (the paper's when unknown)."""
        cfg = self.configs.get(point)
        return float(getattr(cfg, f"capture_margin_{axis}_in")) if cfg is not None else PAPER_MARGIN_IN[axis]


def load_run(results_dir: str | os.PathLike, allow_partial: bool = False) -> RunData:
    """Read a results directory: the outcome table, the manifest and the resolved study.

    Args:
        results_dir: Directory written by ``asal-batch run``.
        allow_partial: Accept a run that has not finished (its completed batches).

    Returns:
        The :class:`RunData`.

    Raises:
        StoreError: When the directory does not exist, is no results directory, is
            incomplete (without ``allow_partial``), or its study.toml disagrees with
            its manifest.
    """
    from asal_batch.study.config import load_study

    root = Path(results_dir)
    if not root.exists():
        raise StoreError(f"results directory {str(root)!r} does not exist")
    if not root.is_dir():
        raise StoreError(f"{str(root)!r} is a file, not a results directory")
    manifest = read_manifest(root)
    expected = manifest["points"] * manifest["batches_per_point"]
    if len(manifest["parts"]) < expected and not allow_partial:
        raise StoreError(f"{root}: the run is incomplete ({len(manifest['parts'])} of {expected} batches); "
                         "continue it with asal-batch run STUDY.toml --resume, or report what is there "
                         "with --partial")
    df = load_results(root, allow_partial=allow_partial)
    notes = []
    if len(manifest["parts"]) < expected:
        notes.append(f"The run is incomplete: {len(manifest['parts'])} of {expected} batches are reported.")

    study, study_path = None, root / "study.toml"
    if study_path.is_file():
        try:
            study = load_study(study_path)
        except ValueError as exc:
            notes.append(f"`study.toml` could not be loaded ({exc}); sweep factors are unknown and the paper's "
                         "capture margins are assumed.")
    else:
        notes.append("There is no `study.toml` (it is written when the run completes); sweep factors are "
                     "unknown and the paper's capture margins are assumed.")
    present = sorted(int(p) for p in df["point"].unique())
    if study is not None:
        all_points = study.points()
        if study.name != manifest.get("study"):
            raise StoreError(f"{study_path} is the study {study.name!r} but {root / 'manifest.json'} holds "
                             f"{manifest.get('study')!r}: the two come from different runs")
        if len(all_points) != manifest["points"]:
            raise StoreError(f"{study_path} describes {len(all_points)} study points but {root / 'manifest.json'} "
                             f"{manifest['points']}: the two come from different runs")
        points = {p: all_points[p] for p in present}
        configs = {p: study.config.replace(**all_points[p]) for p in present}
        sweep = study.sweep
        method = sweep.method if sweep is not None else None
        factors = [name for name, _ in sweep.factors] if sweep is not None else []
        levels = {name: tuple(v) for name, v in sweep.factors} if sweep is not None and method == "grid" else {}
        name, description = study.name, study.description
    else:
        points = {p: {} for p in present}
        configs, method, factors, levels = {}, None, [], {}
        name, description = str(manifest.get("study", root.name)), ""
    return RunData(root=root, df=df, manifest=manifest, name=name, description=description, method=method,
                   factors=factors, levels=levels, points=points, configs=configs, notes=notes)


# ----------------------------------------------------------------------------- tables

def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def point_label(run: RunData, point: int) -> str:
    """``"3: lighting='fixed', fixed_intensity=1.5"``: a point and its overrides."""
    over = run.points.get(point, {})
    desc = ", ".join(f"{k}={_fmt_value(v)}" for k, v in over.items())
    return f"{point}: {desc}" if desc else f"point {point}"


def capture_errors(df: pd.DataFrame) -> pd.DataFrame:
    """The absolute capture errors of every finger pair that closed, one row per capture.

    Args:
        df: The outcome table.

    Returns:
        Columns ``point``, ``install``, ``episode``, ``scenario``, ``side`` (``l``/``r``)
        and ``x``, ``y``, ``z``: |receptacle - finger centre| [in] when those fingers
        closed. A side without a receptacle holds NaN in the outcome table and a side
        whose fingers never closed (the episode failed before the grasp) keeps the
        grasp state's initial zeros on all three axes: neither is a capture, and both
        are left out.
    """
    frames = []
    for side in "lr":
        cols = [f"capture_err_{a}_{side}_in" for a in AXES]
        if not all(c in df.columns for c in cols):
            continue
        e = df[cols].to_numpy(float)
        ok = np.isfinite(e).all(axis=1) & (e != 0.0).any(axis=1)
        sub = df.loc[ok, ["point", "install", "episode", "scenario"]].copy()
        sub["side"] = side
        for a, col in zip(AXES, cols):
            sub[a] = np.abs(df.loc[ok, col].to_numpy(float))
        frames.append(sub)
    if not frames:
        return pd.DataFrame(columns=["point", "install", "episode", "scenario", "side", *AXES])
    return pd.concat(frames, ignore_index=True).sort_values(["point", "episode", "side"], kind="stable")


def _scenarios(values) -> list[str]:
    present = set(values)
    return [s for s in SCENARIO_ORDER if s in present] + sorted(present - set(SCENARIO_ORDER))


def _with_factors(run: RunData, frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` (with a ``point`` column) with the factor columns inserted after it."""
    frame = frame.copy()
    for k, f in enumerate(run.factors):
        frame.insert(1 + k, f, [run.points[int(p)].get(f) for p in frame["point"]])
    return frame


def _pooled(g: pd.DataFrame) -> dict:
    k, n = int(g["successes"].sum()), int(g["episodes"].sum())
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_pct": 100.0 * k / n if n else math.nan,
            "ci_low_pct": 100.0 * lo, "ci_high_pct": 100.0 * hi}


def report_tables(run: RunData) -> dict[str, pd.DataFrame]:
    """Every table of the report, as DataFrames (numbers unformatted).

    Args:
        run: From :func:`load_run`.

    Returns:
        ``success_by_point`` (one row per point: factors, episodes, successes,
        success % with its 95 % Wilson interval, interventions per episode,
        robot time, capture margins and the largest and 99.7th-percentile capture
        errors), ``success_by_scenario`` (per point and scenario, ``all`` included),
        ``installs`` (per point and install), ``failures`` (per point, scenario and
        cause: count, share of episodes %, description), ``interventions`` and
        ``robot_time`` (per point and scenario), ``capture_margins`` (per point,
        scenario and axis), ``truss`` (per point, only when every install of the
        truss ran), ``paper_comparison``, and ``sensitivity`` (multi-factor sweeps only).

    Raises:
        ValueError: When the outcome table lacks a column the summary needs.
    """
    df = run.df
    per_point = {p: summary_tables(df[df["point"] == p].reset_index(drop=True)) for p in run.points}
    errs = capture_errors(df)

    rows, scen_rows, inst, fail_rows, truss_rows = [], [], [], [], []
    for p, t in per_point.items():
        o = t["outcomes"]
        row = {"point": p, **o.loc["all"].to_dict()}
        e = errs[errs["point"] == p]
        for a in AXES:
            m = run.margin(p, a)
            row[f"margin_{a}_in"] = m
            row[f"max_err_{a}_in"] = float(e[a].max()) if len(e) else math.nan
            q = float(np.percentile(e[a], CAPTURE_PERCENTILE)) if len(e) else math.nan
            row[f"p997_err_{a}_in"] = q
            row[f"p997_err_{a}_over_margin"] = q / m
        rows.append(row)
        for s, r in o.iterrows():
            scen_rows.append({"point": p, "scenario": s, **r.to_dict()})
        ins = t["installs"].reset_index()
        ins.insert(0, "point", p)
        inst.append(ins)
        f = t["failures"]
        n_scen = o["episodes"].to_dict()
        for cause, r in f.iterrows():
            for s in [c for c in f.columns if c != "message"]:
                if r[s]:
                    fail_rows.append({"point": p, "scenario": s, "failure": cause, "count": int(r[s]),
                                      "pct_of_episodes": 100.0 * r[s] / n_scen[s], "message": r["message"]})
        if "truss" in t:
            truss_rows.append({"point": p, **t["truss"].iloc[0].to_dict()})

    points = _with_factors(run, pd.DataFrame(rows))
    for c in ("installs", "episodes", "successes"):
        points[c] = points[c].astype(int)
    scen = _with_factors(run, pd.DataFrame(scen_rows))
    for c in ("installs", "episodes", "successes"):
        scen[c] = scen[c].astype(int)
    installs = _with_factors(run, pd.concat(inst, ignore_index=True))
    failures = _with_factors(run, pd.DataFrame(
        fail_rows, columns=["point", "scenario", "failure", "count", "pct_of_episodes", "message"]))

    base = ["point", *run.factors, "scenario", "episodes"]
    inter_cols = [f"{k}_per_episode" for k in INTERVENTIONS] + ["interventions_per_episode"]
    interventions = scen[base + inter_cols].copy()
    robot_time = scen[base + ["robot_time_mean_s", "robot_time_p95_s", "approach_steps_mean",
                              "search_steps_mean"]].copy()

    margin_rows = []
    for p in run.points:
        e = errs[errs["point"] == p]
        for s in _scenarios(e["scenario"]) + ["all"]:
            g = e if s == "all" else e[e["scenario"] == s]
            if not len(g):
                continue
            for a in AXES:
                m = run.margin(p, a)
                q = float(np.percentile(g[a], CAPTURE_PERCENTILE))
                margin_rows.append({
                    "point": p, "scenario": s, "axis": a, "captures": len(g), "margin_in": m,
                    "paper_margin_in": PAPER_MARGIN_IN[a], "mean_abs_err_in": float(g[a].mean()),
                    "p997_abs_err_in": q, "max_abs_err_in": float(g[a].max()), "p997_over_margin": q / m,
                    "beyond_margin_pct": 100.0 * float((g[a] > m).mean())})
    margins = _with_factors(run, pd.DataFrame(margin_rows, columns=[
        "point", "scenario", "axis", "captures", "margin_in", "paper_margin_in", "mean_abs_err_in",
        "p997_abs_err_in", "max_abs_err_in", "p997_over_margin", "beyond_margin_pct"]))

    tables = {"success_by_point": points, "success_by_scenario": scen, "installs": installs,
              "failures": failures, "interventions": interventions, "robot_time": robot_time,
              "capture_margins": margins}
    if truss_rows:
        tables["truss"] = _with_factors(run, pd.DataFrame(truss_rows))
    tables["paper_comparison"] = paper_comparison(run, errs)
    if run.multi_factor and len(points) >= 3:
        outputs = [o for o in SENSITIVITY_OUTPUTS if o in points.columns]
        # Grid levels are the classes: each level's mean is then exactly E[Y | X_i = level].
        tables["sensitivity"] = sens.sensitivity_table(points, run.factors, outputs, discrete=list(run.levels))
    return tables


# ----------------------------------------------------------------------------- paper comparison

def _pct(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100.0 * x:.{digits}f} %"


def _points_text(points) -> str:
    return ("point " if len(points) == 1 else "points ") + ", ".join(map(str, points))


def _share(k: float, n: float) -> float:
    return k / n if n else math.nan


def paper_comparison(run: RunData, errs: pd.DataFrame | None = None) -> pd.DataFrame:
    """Each quantitative result the paper reports beside the simulated value.

    The comparison is made on the *reference points*: the points whose
    configuration is the paper's laboratory (the EpisodeConfig defaults, which
    ``studies/paper_baseline.toml`` writes out), or all points pooled when no
    point is; the lighting rows use the points of each lighting mode instead, and
    the lens row the points of each lens. Where a verdict needs a threshold the
    paper does not give, the threshold is a named choice of this module and the
    ``paper`` column states it.

    Args:
        run: From :func:`load_run`.
        errs: :func:`capture_errors` of the run (computed when not given).

    Returns:
        One row per claim: ``claim``, ``section``, ``paper`` (what it says),
        ``simulated`` (the value from this run), ``agreement`` (``consistent``,
        ``differs`` or ``n/a in this run``) and ``basis`` (the points used).
    """
    from asal_batch.episode import EpisodeConfig

    df = run.df
    errs = capture_errors(df) if errs is None else errs
    ref = [p for p, cfg in run.configs.items() if cfg == EpisodeConfig()]
    if ref:
        basis = f"{_points_text(ref)} (the paper's laboratory: EpisodeConfig defaults)"
    else:
        ref = list(run.points)
        why = ("no point has the paper's laboratory configuration" if run.configs else
               "configuration unknown: no readable study.toml")
        basis = ("the run's single point" if len(ref) == 1 else "all points pooled") + f" ({why})"
    d = df[df["point"].isin(ref)]
    e = errs[errs["point"].isin(ref)]
    rows = []

    def add(claim, section, paper, simulated, agreement, where=basis):
        rows.append({"claim": claim, "section": section, "paper": paper, "simulated": simulated,
                     "agreement": agreement, "basis": where})

    def verdict(ok: bool) -> str:
        return "consistent" if ok else "differs"

    have = set(df.columns)
    # §3: translation estimates.
    if {"images", "within_x", "within_y", "within_z"} <= have and d["images"].sum() > 0:
        n = float(d["images"].sum())
        shares = {a: _share(float(d[f"within_{a}"].sum()), n) for a in AXES}
        sim = ", ".join(f"{a.upper()} {_pct(v, 2)}" for a, v in shares.items()) + f" of {int(n)} estimates"
        add("translation estimates within +/-0.25 in on all three axes", "§3",
            f"\"consistently falling within +/-0.25 in along all three axes\" (read as >= "
            f"{100 * TRANSLATION_CONSISTENT_SHARE:.0f} % on each axis)", sim,
            verdict(min(shares.values()) >= TRANSLATION_CONSISTENT_SHARE))
        share = _share(float(d["angle_off_5deg"].sum()), n) if "angle_off_5deg" in have else math.nan
        if math.isfinite(share):
            add("angle estimates unusable", "§3",
                "yaw/roll expected within ~5 deg; estimates \"far exceed these expected bounds and appear "
                f"almost random\" (read as > {100 * ANGLES_UNUSABLE_SHARE:.0f} % more than 5 deg off)",
                f"{_pct(share)} of estimates more than 5 deg off", verdict(share > ANGLES_UNUSABLE_SHARE))
    else:
        add("translation estimates within +/-0.25 in on all three axes", "§3",
            "\"consistently falling within +/-0.25 in along all three axes\"", "no pose estimates recorded", NA)

    # §3: capture zones (an input of the simulation) and what the errors use of them.
    used = {a: sorted({run.margin(p, a) for p in ref}) for a in AXES}
    same = all(used[a] == [PAPER_MARGIN_IN[a]] for a in AXES)
    def zone(a: str) -> str:
        v = used[a]
        if len(v) <= 3:
            return f"{a.upper()} +/-" + "/".join(f"{m:.4g}" for m in v) + " in"
        return f"{a.upper()} +/-{v[0]:.4g} to {v[-1]:.4g} in ({len(v)} values)"

    sim = ", ".join(zone(a) for a in AXES)
    add("capture zones", "§3", "X +/-0.55 in, Y +/-0.25 in, Z +/-0.8 in (total, chamfers included)",
        sim + ("" if run.configs else " (assumed: study unknown)"),
        "consistent (input)" if same else "differs (input)")
    if len(e):
        ratios = {a: float(np.percentile(e[a] / np.array([run.margin(p, a) for p in e["point"]]),
                                         CAPTURE_PERCENTILE)) for a in AXES}
        q = {a: float(np.percentile(e[a], CAPTURE_PERCENTILE)) for a in AXES}
        sim = "; ".join(f"{a.upper()} {q[a]:.3f} in ({100 * ratios[a]:.0f} % of the point's margin)" for a in AXES)
        add("required pose accuracy at capture", "§3",
            "the pose estimator must provide +/-0.8 in Z, +/-0.55 in X, +/-0.25 in Y for capture",
            f"99.7th percentile of |capture error| over {len(e)} captures: {sim}",
            verdict(max(ratios.values()) <= 1.0))
    else:
        add("required pose accuracy at capture", "§3",
            "the pose estimator must provide +/-0.8 in Z, +/-0.55 in X, +/-0.25 in Y for capture",
            "no finger closed in these points", NA)

    # §3: the 12 mm lens for X accuracy (needs both lenses in the run).
    lens_of = {p: cfg.lens for p, cfg in run.configs.items()}
    if len(set(lens_of.values())) > 1 and "within_x" in have:
        share, p997 = {}, {}
        for lens in sorted(set(lens_of.values())):
            g = df[df["point"].isin([p for p, v in lens_of.items() if v == lens])]
            share[lens] = _share(float(g["within_x"].sum()), float(g["images"].sum()))
            ge = errs[errs["point"].isin(g["point"].unique())]
            p997[lens] = float(np.percentile(ge["x"], CAPTURE_PERCENTILE)) if len(ge) else math.nan
        sim = "; ".join(f"{k}: X estimates within 0.25 in {_pct(v, 2)}, 99.7th pct |X capture error| "
                        f"{p997[k]:.3f} in" for k, v in share.items())
        ok = "12mm" in share and all(share["12mm"] >= v for v in share.values())
        add("12 mm lens chosen for X accuracy", "§3", "the 12 mm lens achieves the required X accuracy "
            "(+/-0.55 in); the 6 mm lens has the wider field of view", sim, verdict(ok), "points by lens")
    else:
        add("12 mm lens chosen for X accuracy", "§3", "the 12 mm lens achieves the required X accuracy "
            "(+/-0.55 in)", "one lens only" if run.configs else "lens unknown (no readable study.toml)", NA,
            "points by lens")

    # §4: joint mating tolerance.
    mis = [c for c in ("misalignment_l_deg", "misalignment_r_deg") if c in have]
    if mis:
        m = d[mis].to_numpy(float)
        m = np.abs(m[np.isfinite(m)])
        n_fail = int((d["failure"] == "joint_misalignment").sum())
        sim = (f"99.7th percentile of the strut-receptacle misalignment {np.percentile(m, CAPTURE_PERCENTILE):.2f} "
               f"deg (max {m.max():.2f}); {n_fail} joint-misalignment failures") if m.size else "no joint mated"
        add("joint mating within 2 deg", "§4", "installation relies on the starting position being within the "
            "2 deg mating tolerance of the truss joint", sim, verdict(n_fail == 0) if m.size else NA)

    # §6 and §8: identification and the operator.
    if "interventions_manual_id" in have:
        k = int((d["interventions_manual_id"] > 0).sum())
        add("target identification fails only when the illumination fails", "§6",
            "\"target identification failure occurred only when the illumination system on the end-effector "
            "failed\" (the simulated lights never fail)",
            f"{k} of {len(d)} episodes ({_pct(_share(k, len(d)), 2)}) needed the operator's manual "
            "identification", verdict(k == 0))
        add("at least one target acquired from the VAP", "§8",
            "\"sufficient to allow acquisition of at least one target\"",
            f"at least {_pct(_share(len(d) - k, len(d)), 2)} of {len(d)} episodes (episodes without any manual "
            "identification; the table does not record the VAP image alone)",
            "consistent" if k == 0 else NA)

    # §7: lighting.
    light = {p: (cfg.lighting, cfg.fixed_intensity) for p, cfg in run.configs.items()}
    bright = [p for p, (mode, level) in light.items() if mode == "fixed" and level >= BRIGHT_FIXED_INTENSITY]
    variable = [p for p, (mode, _) in light.items() if mode == "variable"]
    idc = {"id_fail_below_8in", "id_fail_above_8in", "in_view"}

    def id_rates(pts):
        g = df[df["point"].isin(pts)]
        n = float(g["in_view"].sum())
        return (_share(float(g["id_fail_below_8in"].sum()), n), _share(float(g["id_fail_above_8in"].sum()), n),
                int(n), int(g["id_fail_below_8in"].sum()), int(g["id_fail_above_8in"].sum()))

    paper_fixed = ("one level bright enough at 12 in saturates the CCD at 5.75 in: dots blur and bleed "
                   "together, identification fails at close range")
    if bright and idc <= have:
        near, far, n, kn, kf = id_rates(bright)
        add("fixed lighting fails identification at close range", "§7", paper_fixed,
            f"identification failures per in-view image: {_pct(near, 2)} below 8 in ({kn}), {_pct(far, 2)} at 8 in "
            f"or more ({kf}), of {n} images", verdict(kn > kf),
            f"{_points_text(bright)} (fixed lighting, intensity >= {BRIGHT_FIXED_INTENSITY:g})")
    else:
        add("fixed lighting fails identification at close range", "§7", paper_fixed,
            "no point with fixed lighting at an intensity that suits 12 in" if run.configs else
            "lighting unknown (no readable study.toml)", NA, "points with fixed lighting")
    if variable and idc <= have:
        near, far, n, kn, kf = id_rates(variable)
        ok = near <= CLOSE_ID_FAIL_SOLVED_SHARE
        sim = f"{_pct(near, 2)} of {n} in-view images fail identification below 8 in ({kn})"
        if bright:
            near_b = id_rates(bright)[0]
            sim += f", against {_pct(near_b, 2)} under bright fixed lighting"
            ok = ok and near < near_b
        add("variable lighting solves it", "§7", "\"use of variable intensity lighting solves the problem\" "
            f"(read as <= {100 * CLOSE_ID_FAIL_SOLVED_SHARE:g} % of in-view images failing below 8 in)",
            sim, verdict(ok), f"{_points_text(variable)} (variable lighting)")
    else:
        add("variable lighting solves it", "§7", "\"use of variable intensity lighting solves the problem\"",
            "no point with variable lighting" if run.configs else "lighting unknown (no readable study.toml)",
            NA, "points with variable lighting")

    # §7/§8: the search for the second target.
    if {"needed_search", "search_found"} <= have:
        need = int(d["needed_search"].sum())
        found = int(d["search_found"].sum())
        lo, hi = wilson_interval(found, need) if need else (math.nan, math.nan)
        add("the search finds the second target", "§7, §8",
            "\"the search algorithm has located all targets not originally visible from the VAP\"",
            f"{found} of {need} searches found it ({_pct(_share(found, need))}, 95 % CI [{_pct(lo)}, {_pct(hi)}])"
            if need else "no episode needed the search", verdict(found == need) if need else NA)

    # §8: capture and installation.
    n = len(d)
    k_cap = int(d["failure"].isin(CAPTURE_FAILURES).sum())
    lo, hi = wilson_interval(n - k_cap, n)
    add("receptacle capture in all cases", "§8", "\"the system successfully guided receptacle capture in all cases\"",
        f"{n - k_cap} of {n} episodes captured ({_pct(_share(n - k_cap, n), 2)}, 95 % CI [{_pct(lo)}, {_pct(hi)}])",
        verdict(k_cap == 0))
    k = int(d["success"].sum())
    lo, hi = wilson_interval(k, n)
    add("installations succeed", "§8", "every strut installed (capture in all cases, no failure reported)",
        f"{k} of {n} episodes ({_pct(_share(k, n), 2)}, 95 % CI [{_pct(lo)}, {_pct(hi)}])", verdict(k == n))
    sub = d[d["install"].between(1, TRUSS_INSTALLS)]
    if set(sub["install"]) == set(range(1, TRUSS_INSTALLS + 1)):
        t = summary_tables(sub.reset_index(drop=True))["truss"].iloc[0]
        add("whole truss assembled", "§1.2, §8", f"the {TRUSS_INSTALLS}-strut truss assembled",
            f"P(all {TRUSS_INSTALLS} installs succeed) = {_pct(t.p_all)}, 95 % interval [{_pct(t.ci_low)}, "
            f"{_pct(t.ci_high)}] (Lindstrom-Madden)", verdict(t.p_all == 1.0))
    else:
        add("whole truss assembled", "§1.2, §8", f"the {TRUSS_INSTALLS}-strut truss assembled",
            f"{sub['install'].nunique()} of {TRUSS_INSTALLS} installs in the run", NA)
    return pd.DataFrame(rows, columns=["claim", "section", "paper", "simulated", "agreement", "basis"])


# ----------------------------------------------------------------------------- markdown


# Markdown views: fewer columns than the CSVs, in the order a reader scans them.
_PCT: dict[str, int | str] = {"success_pct": 1, "ci_low_pct": 1, "ci_high_pct": 1, "pct_of_episodes": 1,
                              "beyond_margin_pct": 2}


def _views(run: RunData, t: dict[str, pd.DataFrame]) -> dict[str, tuple[pd.DataFrame, dict]]:
    f = run.factors
    views = {}
    # Factor values span orders of magnitude (metres of sigma, inches of margin).
    pct = {**_PCT, **{name: ".4g" for name in f}}
    p = t["success_by_point"]
    views["success_by_point"] = (p[["point", *f, "installs", "episodes", "successes", "success_pct", "ci_low_pct",
                                    "ci_high_pct", "interventions_per_episode", "robot_time_mean_s"]], pct)
    s = t["success_by_scenario"]
    views["success_by_scenario"] = (s[["point", *f, "scenario", "installs", "episodes", "successes",
                                       "success_pct", "ci_low_pct", "ci_high_pct"]], pct)
    ins = t["installs"]
    weak = ins[ins["successes"] < ins["episodes"]].sort_values(["success_pct", "episodes"], ascending=[True, False],
                                                            kind="stable").head(N_WEAKEST)
    views["installs"] = (weak[["point", *f, "install", "scenario", "episodes", "successes", "success_pct",
                               "ci_low_pct", "ci_high_pct", "interventions_per_episode"]], pct)
    fl = t["failures"]
    if len(fl):
        # Episodes per cause in each scenario and in all, one row per point and cause.
        wide = fl.pivot_table(index=["point", "failure"], columns="scenario", values="count", aggfunc="sum",
                              fill_value=0)
        wide = wide[[c for c in _scenarios(wide.columns) if c != "all"] + ["all"]].reset_index()
        wide.columns.name = None
        share = fl[fl["scenario"] == "all"].set_index(["point", "failure"])
        wide["pct_of_episodes"] = [share.loc[(a, b), "pct_of_episodes"] for a, b in zip(wide["point"], wide["failure"])]
        wide["message"] = [share.loc[(a, b), "message"] for a, b in zip(wide["point"], wide["failure"])]
        wide = _with_factors(run, wide).sort_values(["point", "all"], ascending=[True, False], kind="stable")
        views["failures"] = (wide, pct)
    else:
        views["failures"] = (fl, pct)
    views["interventions"] = (t["interventions"], pct)
    views["robot_time"] = (t["robot_time"], {**pct, "robot_time_mean_s": 1, "robot_time_p95_s": 1,
                                             "approach_steps_mean": 2, "search_steps_mean": 2})
    m = t["capture_margins"]
    if len(m):
        wide = m.pivot_table(index=["point", "scenario"], columns="axis",
                             values=["p997_abs_err_in", "margin_in", "p997_over_margin"], sort=False)
        wide.columns = [f"{a} {v.replace('_abs_err_in', ' |err| [in]').replace('_over_margin', '/margin')}"
                        .replace("margin_in", "margin [in]") for v, a in wide.columns]
        order = [c for a in AXES for c in (f"{a} p997 |err| [in]", f"{a} margin [in]", f"{a} p997/margin")]
        wide = wide[order].reset_index()
        caps = m[m["axis"] == "x"].set_index(["point", "scenario"])["captures"]
        wide.insert(2, "captures", [int(caps.loc[(a, b)]) for a, b in zip(wide["point"], wide["scenario"])])
        views["capture_margins"] = (wide, pct)
    else:
        views["capture_margins"] = (m, {})
    if "truss" in t:
        tr = t["truss"].copy()
        for c in ("p_all", "ci_low", "ci_high"):
            tr[c + "_pct"] = 100.0 * tr[c]
        views["truss"] = (tr[["point", *f, "episodes_per_install_min", "p_all_pct", "ci_low_pct", "ci_high_pct",
                              "interventions_per_truss", "robot_time_per_truss_h"]],
                          {**pct, "p_all_pct": 1, "ci_low_pct": 1, "ci_high_pct": 1, "robot_time_per_truss_h": 2})
    views["paper_comparison"] = (t["paper_comparison"], {})
    if "sensitivity" in t:
        views["sensitivity"] = (t["sensitivity"], {"S1": 3, "S1_raw": 3, "S1_chance95": 3, "p_value": 3, "SRC": 3, "SRC2": 3,
                                                   "R2": 3})
    return views


# ----------------------------------------------------------------------------- figures

def _figure(width: float = 6.4, height: float = 4.2):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _errorbars(rate_pct, lo_pct, hi_pct):
    rate, lo, hi = (np.asarray(v, float) for v in (rate_pct, lo_pct, hi_pct))
    return np.vstack([rate - lo, hi - rate])


def _factor_order(run: RunData, factor: str, values) -> list:
    if factor in run.levels:
        return [v for v in run.levels[factor] if v in set(values)]
    return sorted(set(values), key=lambda v: (str(type(v)), v))


def _fig_success_vs_factor(run: RunData, points: pd.DataFrame, factor: str, path: Path) -> None:
    fig = _figure()
    ax = fig.add_subplot()
    others = [f for f in run.factors if f != factor]
    numeric = sens.is_numeric(points[factor])
    if run.method != "grid" or not others:
        groups = [("", points)]
        title = "each point" if run.method != "grid" else ""
    else:
        keys = points[others].astype(str).agg(", ".join, axis=1)
        n_groups = keys.nunique()
        if n_groups <= MAX_SERIES:
            groups = [(", ".join(f"{o}={_fmt_value(v)}" for o, v in zip(others, g[others].iloc[0])), g)
                      for _, g in points.groupby(keys, sort=False)]
            title = "one series per value of the other factors"
        else:
            groups = [("pooled over the other factors", points)]
            title = "pooled over the other factors"
    levels = _factor_order(run, factor, points[factor])
    # Series that coincide (every point at 100 %, say) would hide each other: give
    # each its own marker and, on a numeric axis, a small sideways shift.
    span = float(np.ptp(points[factor].astype(float))) if numeric else 0.0
    if numeric and len(groups) > 1 and span > 0:
        title += "; series shifted slightly along x"
    for k, (label, g) in enumerate(groups):
        shift = (k - (len(groups) - 1) / 2) * 0.012 * span if len(groups) > 1 else 0.0
        if run.method == "grid" and len(groups) == 1 and others:
            g = pd.DataFrame([{factor: v, **_pooled(g[g[factor] == v])} for v in levels])
        g = g.sort_values(factor, key=(None if numeric else lambda s: s.map({v: i for i, v in enumerate(levels)})))
        yerr = _errorbars(g["success_pct"], g["ci_low_pct"], g["ci_high_pct"])
        if numeric:
            ax.errorbar(g[factor].astype(float) + shift, g["success_pct"], yerr=yerr, capsize=3,
                        marker="osD^vPX*"[k % 8],
                        linestyle="-" if run.method == "grid" else "none", label=label or None)
        else:
            width = 0.8 / len(groups)
            x = np.array([levels.index(v) for v in g[factor]]) - 0.4 + width * (k + 0.5)
            ax.bar(x, g["success_pct"], width=width, yerr=yerr, capsize=3, label=label or None)
    if not numeric:
        ax.set_xticks(range(len(levels)), [_fmt_value(v) for v in levels])
    ax.set_xlabel(factor)
    ax.set_ylabel("success [%] (95 % Wilson interval)")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 105)
    ax.set_title(f"{run.name}: success vs {factor}" + (f"\n({title})" if title else ""), fontsize=10)
    if any(label for label, _ in groups):
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.savefig(path)


def _fig_heatmap(run: RunData, points: pd.DataFrame, f1: str, f2: str, path: Path) -> None:
    rows = _factor_order(run, f1, points[f1])
    cols = _factor_order(run, f2, points[f2])
    rate = np.full((len(rows), len(cols)), np.nan)
    text = [["" for _ in cols] for _ in rows]
    for i, a in enumerate(rows):
        for j, b in enumerate(cols):
            g = points[(points[f1] == a) & (points[f2] == b)]
            if len(g):
                r = _pooled(g)
                rate[i, j] = r["success_pct"]
                text[i][j] = f"{r['success_pct']:.1f}\n[{r['ci_low_pct']:.0f}, {r['ci_high_pct']:.0f}]"
    fig = _figure(1.6 + 1.1 * len(cols), 1.4 + 0.7 * len(rows))
    ax = fig.add_subplot()
    im = ax.imshow(rate, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(cols)):
            ax.text(j, i, text[i][j], ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(cols)), [_fmt_value(v) for v in cols])
    ax.set_yticks(range(len(rows)), [_fmt_value(v) for v in rows])
    ax.set_xlabel(f2)
    ax.set_ylabel(f1)
    others = [f for f in run.factors if f not in (f1, f2)]
    ax.set_title(f"{run.name}: success [%] and 95 % interval" + ("\n(pooled over " + ", ".join(others) + ")" if others else ""),
                 fontsize=9)
    fig.colorbar(im, ax=ax, label="success [%]")
    fig.savefig(path)


def _survival(ax, values, label, **kw) -> None:
    v = np.sort(np.asarray(values, float))
    if not v.size:
        return
    # P(|e| > t) at each observed value: the tail the margin must cover, on a log axis.
    surv = 1.0 - np.arange(1, v.size + 1) / v.size
    ax.step(v, np.maximum(surv, 0.5 / v.size), where="post", label=f"{label} (n={v.size})", **kw)


def _fig_capture(run: RunData, errs: pd.DataFrame, path: Path) -> None:
    fig = _figure(12, 3.8)
    axes = fig.subplots(1, 3)
    scen = _scenarios(errs["scenario"])
    for ax, a in zip(axes, AXES):
        for s in scen:
            _survival(ax, errs.loc[errs["scenario"] == s, a], s)
        ax.axvline(PAPER_MARGIN_IN[a], color="k", linestyle="--", label=f"paper zone +/-{PAPER_MARGIN_IN[a]:g} in")
        swept = sorted({run.margin(p, a) for p in run.points} - {PAPER_MARGIN_IN[a]})
        for k, m in enumerate(swept):
            ax.axvline(m, color="0.5", linestyle=":", label="run's margins" if k == 0 else None)
        ax.axhline(1 - CAPTURE_PERCENTILE / 100, color="r", linewidth=0.8, label="0.3 % tail (99.7th pct)")
        ax.set_yscale("log")
        ax.set_xlabel(f"|capture error {a.upper()}| [in]")
        ax.set_ylabel("fraction of captures beyond")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.suptitle(f"{run.name}: capture errors against the capture zones (paper §3), all points", fontsize=10)
    fig.savefig(path)


def _fig_consumption(run: RunData, errs: pd.DataFrame, path: Path) -> None:
    fig = _figure(12, 3.8)
    axes = fig.subplots(1, 3)
    scen = _scenarios(errs["scenario"])
    for ax, a in zip(axes, AXES):
        m = np.array([run.margin(int(p), a) for p in errs["point"]])
        ratio = errs[a].to_numpy(float) / m if len(errs) else np.empty(0)
        for s in scen:
            _survival(ax, ratio[(errs["scenario"] == s).to_numpy()], s)
        ax.axvline(1.0, color="k", linestyle="--", label="the point's margin")
        ax.axhline(1 - CAPTURE_PERCENTILE / 100, color="r", linewidth=0.8, label="0.3 % tail (99.7th pct)")
        ax.set_yscale("log")
        ax.set_xlabel(f"|capture error {a.upper()}| / margin")
        ax.set_ylabel("fraction of captures beyond")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.suptitle(f"{run.name}: share of the capture zone used, each capture against its point's margin",
                 fontsize=10)
    fig.savefig(path)


def _fig_scenarios(run: RunData, scen: pd.DataFrame, path: Path) -> None:
    order = _scenarios(scen["scenario"][scen["scenario"] != "all"]) + ["all"]
    pts = list(run.points)
    pooled = len(pts) > MAX_SERIES
    fig = _figure(max(6.4, 1.2 * len(order) + 0.3 * len(pts)), 4.2)
    ax = fig.add_subplot()
    groups = [("all points pooled", scen)] if pooled else [(point_label(run, p), scen[scen["point"] == p])
                                                           for p in pts]
    width = 0.8 / len(groups)
    for k, (label, g) in enumerate(groups):
        r = pd.DataFrame([{"scenario": s, **_pooled(g[g["scenario"] == s])} for s in order])
        x = np.arange(len(order)) - 0.4 + width * (k + 0.5)
        ax.bar(x, r["success_pct"], width=width, label=label if len(groups) > 1 or pooled else None,
               yerr=_errorbars(r["success_pct"], r["ci_low_pct"], r["ci_high_pct"]), capsize=2)
    ax.set_xticks(range(len(order)), order)
    ax.set_ylabel("success [%] (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{run.name}: success per scenario (paper §2, §5.2)", fontsize=10)
    if len(groups) > 1 or pooled:
        ax.legend(fontsize=6, loc="lower left")
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path)


def _fig_truss(run: RunData, truss: pd.DataFrame, path: Path) -> None:
    fig = _figure(max(4.0, 0.6 * len(truss) + 2), 4.0)
    ax = fig.add_subplot()
    p = 100.0 * truss["p_all"].to_numpy(float)
    ax.bar(range(len(truss)), p, yerr=_errorbars(p, 100 * truss["ci_low"], 100 * truss["ci_high"]), capsize=4)
    ax.set_xticks(range(len(truss)), [str(v) for v in truss["point"]])
    ax.set_xlabel("study point")
    ax.set_ylabel(f"P(all {TRUSS_INSTALLS} installs succeed) [%]")
    ax.set_ylim(0, 105)
    ax.set_title("whole truss, Lindstrom-Madden 95 % interval", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path)


def _fig_sensitivity(table: pd.DataFrame, path: Path) -> bool:
    outs = [o for o in table["output"].unique() if table.loc[table["output"] == o, "S1"].notna().any()]
    outs = outs[:MAX_SENSITIVITY_PANELS]
    if not outs:
        return False
    ncol = min(3, len(outs))
    nrow = math.ceil(len(outs) / ncol)
    fig = _figure(4.2 * ncol, 3.4 * nrow)
    axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
    for ax, out in zip(axes, outs):
        g = table[table["output"] == out]
        x = np.arange(len(g))
        ax.bar(x - 0.2, g["S1"].fillna(0), width=0.4, label="S1 (binned, bias-corrected)")
        ax.bar(x + 0.2, g["SRC2"].fillna(0), width=0.4, label="SRC^2 (linear)")
        ax.scatter(x - 0.2, g["S1_chance95"], marker="_", s=300, color="k", label="chance level (95 %)", zorder=3)
        ax.set_xticks(x, g["factor"], rotation=20, ha="right", fontsize=7)
        ax.set_ylim(0, 1.05)
        r2 = g["R2"].iloc[0]
        ax.set_title(f"{out}" + (f" (R^2 {r2:.2f})" if math.isfinite(r2) else ""), fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for ax in axes[len(outs):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6)
    fig.suptitle("first-order sensitivity indices from the study points", fontsize=10)
    fig.savefig(path)
    return True


# ----------------------------------------------------------------------------- report

_TITLES = {
    "success_by_point": "Success per study point",
    "success_by_scenario": "Success per point and scenario",
    "truss": "Whole truss",
    "failures": "Failure causes",
    "interventions": "Operator interventions per episode",
    "robot_time": "Robot time",
    "capture_margins": "Capture-margin consumption",
    "installs": "Weakest installs",
    "paper_comparison": "Comparison with the paper",
    "sensitivity": "Sensitivity indices",
}


def build_report(results_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, fmt: str = "png",
                 allow_partial: bool = False) -> dict[str, str]:
    """Write the report of a study run: tables (CSV and Markdown), figures and ``report.md``.

    Args:
        results_dir: Directory written by ``asal-batch run``.
        out_dir: Where to write; default ``results_dir/report``. Files of an earlier
            report there are overwritten.
        fmt: Figure format, ``"png"`` or ``"svg"``.
        allow_partial: Report an unfinished run (its completed batches).

    Returns:
        Relative path in ``out_dir`` (``"report.md"``, ``"tables/failures.csv"``,
        ``"figures/capture_margin.png"``, ...) -> the path written.

    Raises:
        StoreError: When ``results_dir`` is not a complete results directory.
        ValueError: For a bad ``fmt`` or an outcome table without the needed columns.
        OSError: When ``out_dir`` cannot be written.
    """
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r} is not one of {', '.join(FORMATS)}")
    run = load_run(results_dir, allow_partial=allow_partial)
    out = Path(out_dir) if out_dir is not None else run.root / "report"
    if out.exists() and not out.is_dir():
        raise ValueError(f"report directory {str(out)!r} is a file")
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}

    def put(rel: str, text: str) -> None:
        path = out / rel
        path.write_text(text, encoding="utf-8")
        written[rel] = str(path)

    tables = report_tables(run)
    views = _views(run, tables)
    for name, table in tables.items():
        rel = f"tables/{name}.csv"
        table.to_csv(out / rel, index=False)
        written[rel] = str(out / rel)
        view, digits = views[name]
        put(f"tables/{name}.md", f"# {_TITLES[name]}\n\n{markdown_table(view, digits)}\n")

    figs: dict[str, list[str]] = {}

    def fig(section: str, stem: str, draw) -> None:
        rel = f"figures/{stem}.{fmt}"
        if draw(out / rel) is not False:
            written[rel] = str(out / rel)
            figs.setdefault(section, []).append(rel)

    points = tables["success_by_point"]
    if run.factors and len(points) > 1:
        for f in run.factors:
            fig("success_by_point", f"success_vs_{f}", lambda p, f=f: _fig_success_vs_factor(run, points, f, p))
        if run.method == "grid":
            for f1, f2 in list(itertools.combinations(run.factors, 2))[:MAX_HEATMAPS]:
                fig("success_by_point", f"heatmap_{f1}__{f2}", lambda p, a=f1, b=f2: _fig_heatmap(run, points, a, b, p))
    fig("success_by_scenario", "success_by_scenario",
        lambda p: _fig_scenarios(run, tables["success_by_scenario"], p))
    errs = capture_errors(run.df)
    if len(errs):
        fig("capture_margins", "capture_margin", lambda p: _fig_capture(run, errs, p))
        fig("capture_margins", "capture_consumption", lambda p: _fig_consumption(run, errs, p))
    if "truss" in tables:
        fig("truss", "truss_success", lambda p: _fig_truss(run, tables["truss"], p))
    if "sensitivity" in tables:
        fig("sensitivity", "sensitivity", lambda p: _fig_sensitivity(tables["sensitivity"], p))

    put("report.md", _report_markdown(run, tables, views, figs))
    return dict(sorted(written.items()))


def _report_markdown(run: RunData, tables, views, figs) -> str:
    df = run.df
    m = run.manifest
    lines = [f"# Report: {run.name}", ""]
    if run.description:
        lines += [run.description, ""]
    sweep = (f"{run.method} sweep of {', '.join(run.factors)}" if run.method else "a single study point")
    lines += [
        (f"- results: `{run.root}` ({len(df)} episodes, {df['install'].nunique()} installs, "
         f"{len(run.points)} of {m['points']} study points; {sweep})"),
        ("- rates carry 95 % Wilson score intervals; the whole truss the Lindstrom-Madden interval "
         "(`asal_batch.study.summary`)"),
        "- every table is also in `tables/` as CSV (all columns, unrounded) and Markdown",
        "",
        "Load the outcome table (one row per episode, every column of the run) into pandas with one call:",
        "",
        "```python",
        "from asal_batch.study.store import load_results",
        f"df = load_results({str(run.root)!r})",
        "```",
        "",
    ]
    for note in run.notes:
        lines += [f"> {note}", ""]
    if run.points and len(run.points) > 1:
        lines += ["Study points:", ""]
        lines += [f"- {point_label(run, p)}" for p in run.points]
        lines.append("")

    explain = {
        "success_by_point": "Success rate per study point; the figures show it against each swept factor "
                            "(numeric factors on an axis, categorical as bars) and, for grids, as heatmaps of "
                            "each pair of factors.",
        "capture_margins": f"The {CAPTURE_PERCENTILE:g}th percentile of |capture error| (receptacle against the "
                           "finger centre when the fingers closed) per axis, against the point's capture margin "
                           "(paper §3: X +/-0.55, Y +/-0.25, Z +/-0.8 in). A ratio near 1 means the margin is used "
                           "up by 3 captures in 1000. The figures show the fraction of captures beyond each error "
                           "(log scale): the curve crosses the red line at the 99.7th percentile.",
        "installs": f"The {N_WEAKEST} point-install pairs with the lowest success (only those that failed at least "
                    "once); `tables/installs.csv` lists every install of every point.",
        "failures": "Episodes per failure cause in each scenario and in all, per point; `pct_of_episodes` is "
                    "the share of the point's episodes.",
        "paper_comparison": "Each result the paper reports beside the value simulated here. Thresholds the "
                            "paper does not give are stated in the `paper` column.",
        "sensitivity": "First-order indices S1 = Var(E[Y|X_i]) / Var(Y) of point-level outputs, estimated from "
                       "the points by the binned (correlation-ratio) given-data estimator, bias-corrected for "
                       "the classes (epsilon squared); `S1_chance95` is what a factor with no effect reaches by "
                       "chance (95th percentile over random permutations of the factor against the output) and "
                       "`p_value` how often a permutation reaches the observed S1; `above_chance` is p < 0.05 "
                       "(with many output-factor pairs about one in twenty ineffective ones passes by chance). Standardized regression coefficients (SRC, with the linear fit's R2) are the "
                       "cross-check: SRC2 near S1 with R2 near 1 means a nearly linear dependence; a large SRC2 "
                       "with a small S1 usually means too few points per class for the binned estimate. "
                       "First-order indices leave out interactions (a factor that acts only together with "
                       "another): 1 - sum of S1 is the share left to interactions and noise "
                       "(`asal_batch.study.sensitivity`).",
    }
    order = ["success_by_point", "success_by_scenario", "truss", "failures", "interventions", "robot_time",
             "capture_margins", "installs", "paper_comparison", "sensitivity"]
    for name in order:
        if name not in tables:
            continue
        view, digits = views[name]
        lines += [f"## {_TITLES[name]}", ""]
        if name in explain:
            lines += [explain[name], ""]
        if name == "failures" and len(view) == 0:
            lines += ["No episode failed.", ""]
        elif name == "installs" and len(view) == 0:
            lines += ["Every install succeeded in every episode.", ""]
        else:
            lines += [markdown_table(view, digits), ""]
        for rel in figs.get(name, []):
            lines += [f"![{Path(rel).stem}]({rel})", ""]
        lines += [f"Table: [`tables/{name}.csv`](tables/{name}.csv)", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line

def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``asal-batch report``.

    Args:
        p: The subcommand's parser.
    """
    p.add_argument("results", metavar="RESULTS_DIR", help="results directory of asal-batch run")
    p.add_argument("--out", metavar="DIR", default=None, help="report directory (default RESULTS_DIR/report)")
    p.add_argument("--format", dest="fmt", choices=FORMATS, default="png", help="figure format (default png)")
    p.add_argument("--partial", action="store_true",
                   help="report an unfinished run from the batches it has completed")


def run_report(args: argparse.Namespace) -> int:
    """Run ``asal-batch report``: write the report and print where it is.

    Args:
        args: Parsed by a parser given :func:`add_report_arguments`.

    Returns:
        0. Bad input raises ``StoreError``/``ValueError``/``OSError``, which the
        command line prints as one line.
    """
    written = build_report(args.results, args.out, fmt=getattr(args, "fmt", "png"),
                           allow_partial=getattr(args, "partial", False))
    n_tables = sum(1 for k in written if k.startswith("tables/") and k.endswith(".csv"))
    n_figs = sum(1 for k in written if k.startswith("figures/"))
    print(f"wrote {written['report.md']} ({n_tables} tables, {n_figs} figures)")
    return 0
