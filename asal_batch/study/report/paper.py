"""The paper comparison: each quantitative result the paper reports beside the simulated value.

:func:`paper_comparison` makes one row per claim, grouped by the paper's sections:
the pose estimates and capture zones (§3), joint mating (§4), identification and
the operator (§6, §8), lighting (§7), the search (§7, §8), and capture, installation
and the whole truss (§8). Where a verdict needs a threshold the paper does not
give, the threshold is a named choice below and the ``paper`` column states it.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch.episode import EpisodeConfig
from asal_batch.study.report.data import AXES, CAPTURE_PERCENTILE, PAPER_MARGIN_IN, RunData, capture_errors
from asal_batch.study.schema import config_defaults
from asal_batch.study.summary import TRUSS_INSTALLS, summary_tables, wilson_interval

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
BRIGHT_FIXED_INTENSITY = config_defaults()["fixed_intensity"]
#: choice: a capture half-width the physics gives within this share of the paper's
#: (§3) reproduces it (the contact model's chamfer and friction are choices).
ZONE_REL_TOL = 0.15
#: The lens the paper chose for X accuracy (§3), and the one with the wider field of view.
PAPER_LENS = C.DEFAULT_LENS
WIDE_LENS = min(C.LENS_FOCAL_MM, key=C.LENS_FOCAL_MM.get)
#: The agreement of a claim this run cannot check.
NA = "n/a in this run"
#: Columns of the comparison table.
COLUMNS = ["claim", "section", "paper", "simulated", "agreement", "basis"]

# The paper's numbers as its sentences give them, from the constants.
_ACC = f"{C.POSE_ACCURACY_IN:g}"
_ANGLE = f"{C.ANGLE_ESTIMATE_BAD_DEG:g}"
_NEAR = f"{C.ID_FAIL_NEAR_RANGE_IN:g}"
_MARGIN = {a: f"{PAPER_MARGIN_IN[a]:g}" for a in AXES}
_NO_STUDY = "(no readable study.toml)"


def _pct(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100.0 * x:.{digits}f} %"


def _points_text(points) -> str:
    return ("point " if len(points) == 1 else "points ") + ", ".join(map(str, points))


def _share(k: float, n: float) -> float:
    return k / n if n else math.nan


def _verdict(ok: bool) -> str:
    return "consistent" if ok else "differs"


def _lens_words(lens: str) -> str:
    return f"{C.LENS_FOCAL_MM[lens]:g} mm"


class _Claims:
    """The rows of the comparison, and the reference points most claims are judged on.

    The reference points are those whose configuration is the paper's laboratory
    (the EpisodeConfig defaults), or all points pooled when no point is.

    Attributes:
        run: The run.
        errs: Capture errors of every point.
        ref: The reference points; ``d`` and ``e`` are their episodes and captures.
        basis: How the reference points were chosen, for the ``basis`` column.
        have: Columns of the outcome table.
        rows: The claims so far.
    """

    def __init__(self, run: RunData, errs: pd.DataFrame):
        self.run, self.errs = run, errs
        df = run.df
        ref = [p for p, cfg in run.configs.items() if cfg == EpisodeConfig()]
        if ref:
            basis = f"{_points_text(ref)} (the paper's laboratory: EpisodeConfig defaults)"
        else:
            ref = list(run.points)
            why = ("no point has the paper's laboratory configuration" if run.configs else
                   "configuration unknown: no readable study.toml")
            basis = ("the run's single point" if len(ref) == 1 else "all points pooled") + f" ({why})"
        self.ref, self.basis = ref, basis
        self.d = df[df["point"].isin(ref)]
        self.e = errs[errs["point"].isin(ref)]
        self.have = set(df.columns)
        self.rows: list[dict] = []

    def add(self, claim, section, paper, simulated, agreement, where=None) -> None:
        """Append one claim; ``where`` defaults to the reference points."""
        self.rows.append({"claim": claim, "section": section, "paper": paper, "simulated": simulated,
                          "agreement": agreement, "basis": self.basis if where is None else where})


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
        run: From :func:`~asal_batch.study.report.data.load_run`.
        errs: :func:`~asal_batch.study.report.data.capture_errors` of the run
            (computed when not given).

    Returns:
        One row per claim: ``claim``, ``section``, ``paper`` (what it says),
        ``simulated`` (the value from this run), ``agreement`` (``consistent``,
        ``differs`` or ``n/a in this run``) and ``basis`` (the points used).
    """
    claims = _Claims(run, capture_errors(run.df) if errs is None else errs)
    for section in (_pose_estimates, _capture_zones, _lens, _joint_mating, _identification, _lighting,
                    _search, _installation):
        section(claims)
    return pd.DataFrame(claims.rows, columns=COLUMNS)


def _pose_estimates(c: _Claims) -> None:
    """§3: the translation estimates, and the angle estimates."""
    d, have = c.d, c.have
    claim = f"translation estimates within +/-{_ACC} in on all three axes"
    quote = f"\"consistently falling within +/-{_ACC} in along all three axes\""
    if not ({"images", "within_x", "within_y", "within_z"} <= have and d["images"].sum() > 0):
        c.add(claim, "§3", quote, "no pose estimates recorded", NA)
        return
    n = float(d["images"].sum())
    shares = {a: _share(float(d[f"within_{a}"].sum()), n) for a in AXES}
    sim = ", ".join(f"{a.upper()} {_pct(v, 2)}" for a, v in shares.items()) + f" of {int(n)} estimates"
    c.add(claim, "§3", f"{quote} (read as >= {100 * TRANSLATION_CONSISTENT_SHARE:.0f} % on each axis)", sim,
          _verdict(min(shares.values()) >= TRANSLATION_CONSISTENT_SHARE))
    share = _share(float(d["angle_off_5deg"].sum()), n) if "angle_off_5deg" in have else math.nan
    if math.isfinite(share):
        c.add("angle estimates unusable", "§3",
              f"yaw/roll expected within ~{_ANGLE} deg; estimates \"far exceed these expected bounds and appear "
              f"almost random\" (read as > {100 * ANGLES_UNUSABLE_SHARE:.0f} % more than {_ANGLE} deg off)",
              f"{_pct(share)} of estimates more than {_ANGLE} deg off", _verdict(share > ANGLES_UNUSABLE_SHARE))


def _capture_zones(c: _Claims) -> None:
    """§3: the capture zones the contact physics gives the points' hardware, and what
    the errors use of them."""
    run, e = c.run, c.e
    used = {a: sorted({round(run.margin(p, a), 3) for p in c.ref}) for a in AXES}
    close = all(abs(m - PAPER_MARGIN_IN[a]) <= ZONE_REL_TOL * PAPER_MARGIN_IN[a] for a in AXES for m in used[a])

    def zone(a: str) -> str:
        v = used[a]
        if len(v) <= 3:
            return f"{a.upper()} +/-" + "/".join(f"{m:.3f}" for m in v) + " in"
        return f"{a.upper()} +/-{v[0]:.3f} to {v[-1]:.3f} in ({len(v)} values)"

    sim = "contact physics of the fingers and the vee groove (the narrower sign): " + ", ".join(
        zone(a) for a in AXES)
    c.add("capture zones", "§3",
          f"X +/-{_MARGIN['x']} in, Y +/-{_MARGIN['y']} in, Z +/-{_MARGIN['z']} in (total, chamfers included; "
          f"read as within {100 * ZONE_REL_TOL:.0f} %)",
          sim + ("" if run.configs else " (assumed: study unknown)"), _verdict(close))
    required = (f"the pose estimator must provide +/-{_MARGIN['z']} in Z, +/-{_MARGIN['x']} in X, "
                f"+/-{_MARGIN['y']} in Y for capture")
    if not len(e):
        c.add("required pose accuracy at capture", "§3", required, "no finger closed in these points", NA)
        return
    ratios = {a: float(np.percentile(e[a] / np.array([run.margin(p, a) for p in e["point"]]),
                                     CAPTURE_PERCENTILE)) for a in AXES}
    q = {a: float(np.percentile(e[a], CAPTURE_PERCENTILE)) for a in AXES}
    sim = "; ".join(f"{a.upper()} {q[a]:.3f} in ({100 * ratios[a]:.0f} % of the point's margin)" for a in AXES)
    c.add("required pose accuracy at capture", "§3", required,
          f"99.7th percentile of |capture error| over {len(e)} captures: {sim}",
          _verdict(max(ratios.values()) <= 1.0))


def _lens(c: _Claims) -> None:
    """§3: the paper's lens for X accuracy (needs both lenses in the run)."""
    run, df = c.run, c.run.df
    claim = f"{_lens_words(PAPER_LENS)} lens chosen for X accuracy"
    achieves = (f"the {_lens_words(PAPER_LENS)} lens achieves the required X accuracy "
                f"(+/-{_MARGIN['x']} in)")
    lens_of = {p: cfg.lens for p, cfg in run.configs.items()}
    if not (len(set(lens_of.values())) > 1 and "within_x" in c.have):
        c.add(claim, "§3", achieves, "one lens only" if run.configs else f"lens unknown {_NO_STUDY}", NA,
              "points by lens")
        return
    share, p997 = {}, {}
    for lens in sorted(set(lens_of.values())):
        g = df[df["point"].isin([p for p, v in lens_of.items() if v == lens])]
        share[lens] = _share(float(g["within_x"].sum()), float(g["images"].sum()))
        ge = c.errs[c.errs["point"].isin(g["point"].unique())]
        p997[lens] = float(np.percentile(ge["x"], CAPTURE_PERCENTILE)) if len(ge) else math.nan
    sim = "; ".join(f"{k}: X estimates within {_ACC} in {_pct(v, 2)}, 99.7th pct |X capture error| "
                    f"{p997[k]:.3f} in" for k, v in share.items())
    ok = PAPER_LENS in share and all(share[PAPER_LENS] >= v for v in share.values())
    c.add(claim, "§3", f"{achieves}; the {_lens_words(WIDE_LENS)} lens has the wider field of view", sim,
          _verdict(ok), "points by lens")


def _joint_mating(c: _Claims) -> None:
    """§4: the joint mating tolerance."""
    d = c.d
    mis = [col for col in ("misalignment_l_deg", "misalignment_r_deg") if col in c.have]
    if not mis:
        return
    m = d[mis].to_numpy(float)
    m = np.abs(m[np.isfinite(m)])
    n_fail = int((d["failure"] == "joint_misalignment").sum())
    sim = (f"99.7th percentile of the strut-receptacle misalignment {np.percentile(m, CAPTURE_PERCENTILE):.2f} "
           f"deg (max {m.max():.2f}); {n_fail} joint-misalignment failures") if m.size else "no joint mated"
    tol = f"{C.JOINT_MATING_TOLERANCE_DEG:g}"
    c.add(f"joint mating within {tol} deg", "§4", "installation relies on the starting position being within the "
          f"{tol} deg mating tolerance of the truss joint", sim, _verdict(n_fail == 0) if m.size else NA)


def _identification(c: _Claims) -> None:
    """§6 and §8: identification, and the operator's manual identification."""
    d = c.d
    if "interventions_manual_id" not in c.have:
        return
    k = int((d["interventions_manual_id"] > 0).sum())
    c.add("target identification fails only when the illumination fails", "§6",
          "\"target identification failure occurred only when the illumination system on the end-effector "
          "failed\" (the simulated lights never fail)",
          f"{k} of {len(d)} episodes ({_pct(_share(k, len(d)), 2)}) needed the operator's manual "
          "identification", _verdict(k == 0))
    c.add("at least one target acquired from the VAP", "§8",
          "\"sufficient to allow acquisition of at least one target\"",
          f"at least {_pct(_share(len(d) - k, len(d)), 2)} of {len(d)} episodes (episodes without any manual "
          "identification; the table does not record the VAP image alone)",
          "consistent" if k == 0 else NA)


def _id_rates(df: pd.DataFrame, pts) -> tuple:
    """Identification failures per in-view image of ``pts``: ``(near, far, images, k_near, k_far)``."""
    g = df[df["point"].isin(pts)]
    n = float(g["in_view"].sum())
    return (_share(float(g["id_fail_below_8in"].sum()), n), _share(float(g["id_fail_above_8in"].sum()), n),
            int(n), int(g["id_fail_below_8in"].sum()), int(g["id_fail_above_8in"].sum()))


def _lighting(c: _Claims) -> None:
    """§7: bright fixed lighting fails identification at close range; variable lighting solves it."""
    run, df = c.run, c.run.df
    light = {p: (cfg.lighting, cfg.fixed_intensity) for p, cfg in run.configs.items()}
    bright = [p for p, (mode, level) in light.items() if mode == "fixed" and level >= BRIGHT_FIXED_INTENSITY]
    variable = [p for p, (mode, _) in light.items() if mode == "variable"]
    counted = {"id_fail_below_8in", "id_fail_above_8in", "in_view"} <= c.have
    vap, pose_e = f"{C.VAP_RANGE_IN:g}", f"{C.POSE_E_RANGE_IN:g}"
    paper_fixed = (f"one level bright enough at {vap} in saturates the CCD at {pose_e} in: dots blur and bleed "
                   "together, identification fails at close range")
    if bright and counted:
        near, far, n, kn, kf = _id_rates(df, bright)
        c.add("fixed lighting fails identification at close range", "§7", paper_fixed,
              f"identification failures per in-view image: {_pct(near, 2)} below {_NEAR} in ({kn}), "
              f"{_pct(far, 2)} at {_NEAR} in or more ({kf}), of {n} images", _verdict(kn > kf),
              f"{_points_text(bright)} (fixed lighting, intensity >= {BRIGHT_FIXED_INTENSITY:g})")
    else:
        c.add("fixed lighting fails identification at close range", "§7", paper_fixed,
              f"no point with fixed lighting at an intensity that suits {vap} in" if run.configs else
              f"lighting unknown {_NO_STUDY}", NA, "points with fixed lighting")
    solves = "\"use of variable intensity lighting solves the problem\""
    if not (variable and counted):
        c.add("variable lighting solves it", "§7", solves,
              "no point with variable lighting" if run.configs else f"lighting unknown {_NO_STUDY}",
              NA, "points with variable lighting")
        return
    near, far, n, kn, kf = _id_rates(df, variable)
    ok = near <= CLOSE_ID_FAIL_SOLVED_SHARE
    sim = f"{_pct(near, 2)} of {n} in-view images fail identification below {_NEAR} in ({kn})"
    if bright:
        near_b = _id_rates(df, bright)[0]
        sim += f", against {_pct(near_b, 2)} under bright fixed lighting"
        ok = ok and near < near_b
    c.add("variable lighting solves it", "§7",
          f"{solves} (read as <= {100 * CLOSE_ID_FAIL_SOLVED_SHARE:g} % of in-view images failing below {_NEAR} in)",
          sim, _verdict(ok), f"{_points_text(variable)} (variable lighting)")


def _search(c: _Claims) -> None:
    """§7 and §8: the search for the second target."""
    d = c.d
    if not {"needed_search", "search_found"} <= c.have:
        return
    need = int(d["needed_search"].sum())
    found = int(d["search_found"].sum())
    lo, hi = wilson_interval(found, need) if need else (math.nan, math.nan)
    c.add("the search finds the second target", "§7, §8",
          "\"the search algorithm has located all targets not originally visible from the VAP\"",
          f"{found} of {need} searches found it ({_pct(_share(found, need))}, 95 % CI [{_pct(lo)}, {_pct(hi)}])"
          if need else "no episode needed the search", _verdict(found == need) if need else NA)


def _installation(c: _Claims) -> None:
    """§8: capture, installation, and the whole truss."""
    d = c.d
    n = len(d)
    k_cap = int(d["failure"].isin(CAPTURE_FAILURES).sum())
    lo, hi = wilson_interval(n - k_cap, n)
    c.add("receptacle capture in all cases", "§8",
          "\"the system successfully guided receptacle capture in all cases\"",
          f"{n - k_cap} of {n} episodes captured ({_pct(_share(n - k_cap, n), 2)}, 95 % CI [{_pct(lo)}, {_pct(hi)}])",
          _verdict(k_cap == 0))
    k = int(d["success"].sum())
    lo, hi = wilson_interval(k, n)
    c.add("installations succeed", "§8", "every strut installed (capture in all cases, no failure reported)",
          f"{k} of {n} episodes ({_pct(_share(k, n), 2)}, 95 % CI [{_pct(lo)}, {_pct(hi)}])", _verdict(k == n))
    sub = d[d["install"].between(1, TRUSS_INSTALLS)]
    truss = f"the {TRUSS_INSTALLS}-strut truss assembled"
    if set(sub["install"]) == set(range(1, TRUSS_INSTALLS + 1)):
        t = summary_tables(sub.reset_index(drop=True))["truss"].iloc[0]
        c.add("whole truss assembled", "§1.2, §8", truss,
              f"P(all {TRUSS_INSTALLS} installs succeed) = {_pct(t.p_all)}, 95 % interval [{_pct(t.ci_low)}, "
              f"{_pct(t.ci_high)}] (Lindstrom-Madden)", _verdict(t.p_all == 1.0))
    else:
        c.add("whole truss assembled", "§1.2, §8", truss,
              f"{sub['install'].nunique()} of {TRUSS_INSTALLS} installs in the run", NA)
