"""SALib in the studies: the ``saltelli`` sweep, Sobol' and episode-level indices, the report.

No simulator runs here (nothing is compiled): the outputs are known test functions
(Ishigami) and synthetic episode tables, and the report test writes a synthetic
results directory with the real :class:`~asal_batch.study.store.ResultStore`, so
that the expected indices are known. The module takes a few seconds.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asal_batch.study import StudyError, load_study
from asal_batch.study import salib as sens
from asal_batch.study.report import build_report, load_run, report_tables
from asal_batch.study.store import ResultStore
from asal_batch.study.sweep import MAX_POINTS, Sweep, SweepWarning, _raw_points, expand_points

STUDIES = Path(__file__).resolve().parent.parent / "studies"
HEAD = '[study]\nname = "salt"\ninstalls = "1-4"\nepisodes = 2\nbatch_size = 8\nseed = 3\n'
SALTELLI = HEAD + ('[sweep]\nmethod = "saltelli"\npoints = N\n[sweep.factors]\n'
                   'robot_bias_sigma = { low = 0.0, high = 0.01 }\n'
                   'vap_arrival_sigma = { low = 0.001, high = 0.005 }\n'
                   'max_attempts = { low = 1, high = 3 }\n')

#: Ishigami function (a = 7, b = 0.1) on [-pi, pi]^3: analytic first and total indices
#: (Saltelli et al. 2008, "Global sensitivity analysis: the primer", §4.7).
ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)


def write(tmp_path: Path, text: str, name: str = "salt.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def ishigami(x: np.ndarray) -> np.ndarray:
    return np.sin(x[:, 0]) + 7.0 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])


# -- the saltelli sweep -------------------------------------------------------------------

def test_saltelli_sweep_expands_to_n_2d_plus_2_points_fixed_by_the_seed(tmp_path):
    study = load_study(write(tmp_path, SALTELLI.replace("points = N", "points = 8")))
    points = expand_points(study)
    assert len(points) == 8 * (2 * 3 + 2) == study.sweep.n_points
    x = np.array([p["robot_bias_sigma"] for p in points])
    assert ((x >= 0.0) & (x <= 0.01)).all()
    assert all(isinstance(p["max_attempts"], int) and 1 <= p["max_attempts"] <= 3 for p in points)
    # SALib's pick-freeze order: row 1 (AB_0) is row 0 (A) with factor 0 from B (row 7).
    a, ab0, b = points[0], points[1], points[7]
    assert ab0["robot_bias_sigma"] == b["robot_bias_sigma"]
    assert ab0["vap_arrival_sigma"] == a["vap_arrival_sigma"] and ab0["max_attempts"] == a["max_attempts"]
    assert expand_points(study) == points
    text = SALTELLI.replace("points = N", "points = 8").replace("seed = 3", "seed = 4")
    other = load_study(write(tmp_path, text, "other.toml"))
    assert expand_points(other) != points


def test_saltelli_sweep_round_trips_through_toml(tmp_path):
    study = load_study(write(tmp_path, SALTELLI.replace("points = N", "points = 4")))
    lines = study.sweep.to_toml()
    assert lines[:3] == ["[sweep]", 'method = "saltelli"', "points = 4"]
    again = load_study(write(tmp_path, study.to_toml(), "copy.toml"))
    assert again.sweep == study.sweep and again.points() == study.points()
    assert study.sweep.salib_problem() == {"num_vars": 3,
                                           "names": ["robot_bias_sigma", "vap_arrival_sigma", "max_attempts"],
                                           "bounds": [[0.0, 0.01], [0.001, 0.005], [1.0, 3.0]]}


def test_shipped_saltelli_example_loads():
    with warnings.catch_warnings():
        warnings.simplefilter("error", SweepWarning)  # the example uses a power of two
        study = load_study(STUDIES / "saltelli_example.toml")
    assert study.sweep.method == "saltelli" and len(study.sweep.factors) == 4
    assert len(study.points()) == study.sweep.points * 10


def test_base_sample_not_a_power_of_two_warns_like_salib(tmp_path):
    path = write(tmp_path, SALTELLI.replace("points = N", "points = 6"))
    with pytest.warns(SweepWarning, match=r"points = 6 is not a power of two.*choose 4 or 8"):
        study = load_study(path)
    assert len(study.points()) == 6 * 8  # runs all the same, as SALib does


BAD = [
    ("points = 4\n[sweep.factors]\nspeed = [1.0, 2.0]\n", ["factors.speed", "must be a range", "'saltelli'"]),
    ("[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n", ["points is missing", "base sample N"]),
    ("points = 1\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n", ["points = 1", "at least 2"]),
    ("points = 4\n[sweep.factors]\nspeed = { low = 2.0, high = 1.0 }\n", ["low must be less than high"]),
    ("points = 4\n[sweep.factors]\nlighting = { low = 0, high = 1 }\n", ["lighting is not a number"]),
    ("points = 2048\n[sweep.factors]\nspeed = { low = 1.0, high = 2.0 }\n"
     "robot_bias_sigma = { low = 0.0, high = 0.01 }\n",
     ["points = 2048 with 2 factors expands to 12288 study points", f"more than {MAX_POINTS}"]),
]


@pytest.mark.parametrize("text, expected", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_saltelli_sweep_is_named(tmp_path, text, expected):
    path = write(tmp_path, HEAD + '[sweep]\nmethod = "saltelli"\n' + text)
    with pytest.raises(StudyError) as info:
        load_study(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: [sweep] "), msg
    for part in expected:
        assert part in msg, (part, msg)


# -- Sobol' indices of the design ---------------------------------------------------------

def test_saltelli_design_recovers_the_ishigami_indices():
    """N = 1024 base samples (8192 evaluations), seed 3: every index within 0.05 of its value.

    The tolerance is about twice the 95 % bootstrap half-width SALib gives at this N
    (0.02-0.08 for ST), so a correct estimator passes for any seed with room to spare.
    """
    # The design of the sweep itself (factor names are not checked below parse_sweep).
    sweep = Sweep(method="saltelli", points=1024,
                  factors=tuple((f, (-math.pi, math.pi)) for f in ("x1", "x2", "x3")))
    pts = pd.DataFrame(_raw_points(sweep, seed=3))
    assert len(pts) == 1024 * 8
    pts["y"] = ishigami(pts[["x1", "x2", "x3"]].to_numpy())
    first, second = sens.saltelli_indices(pts, sweep.salib_problem(), ["y"], seed=3)
    assert list(first["factor"]) == ["x1", "x2", "x3"]
    np.testing.assert_allclose(first["S1"], ISHIGAMI_S1, atol=0.05)
    np.testing.assert_allclose(first["ST"], ISHIGAMI_ST, atol=0.05)
    assert (first["S1_conf"] > 0).all() and (first["ST_conf"] > 0).all()
    # The only interaction of the Ishigami function is x1 with x3: S13 = ST1 - S1 = 0.2437.
    s2 = second.set_index(["factor_1", "factor_2"])["S2"]
    assert abs(s2[("x1", "x3")] - 0.2437) < 0.1 and abs(s2[("x1", "x2")]) < 0.1
    again, _ = sens.saltelli_indices(pts, sweep.salib_problem(), ["y"], seed=3)
    pd.testing.assert_frame_equal(first, again)  # the bootstrap is seeded (seed 0 as well)


def test_saltelli_indices_name_what_they_cannot_estimate():
    problem = {"num_vars": 2, "names": ["a", "b"], "bounds": [[0, 1], [0, 1]]}
    pts = pd.DataFrame({"flat": np.ones(12), "gap": np.r_[np.arange(11.0), np.nan]})
    first, second = sens.saltelli_indices(pts, problem, ["flat", "gap"])
    assert first["S1"].isna().all() and len(second) == 2
    assert "does not vary" in first["note"].iloc[0] and "missing at 1 of 12" in first["note"].iloc[2]
    with pytest.raises(ValueError, match="N x 6 points, not 11"):
        sens.saltelli_indices(pts.iloc[:11], problem, ["flat"])


# -- episode-level indices ----------------------------------------------------------------

def synthetic_episodes(n: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Episodes whose limit state depends strongly on p_a, weakly on p_b, not on p_c."""
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"point": 0, "episode": np.arange(n), "p_a": rng.normal(size=n),
                       "p_b": rng.normal(size=n), "p_c": rng.normal(size=n), "p_zero": 0.0,
                       "robot_time_s": rng.normal(30, 1, n), "lamps_failed": np.int32(0)})
    df["limit_state"] = 1.5 - 1.0 * df["p_a"] ** 2 - 0.5 * df["p_b"] + 0.1 * rng.normal(size=n)
    df["success"] = df["limit_state"] >= 0
    return df


def test_drawn_inputs_rule_and_output_choice():
    df = synthetic_episodes(50)
    # p_* columns that vary; not the constant p_zero or lamps_failed, never an outcome.
    assert sens.drawn_inputs(df) == ["p_a", "p_b", "p_c"]
    assert sens.episode_output(df) == "limit_state"
    assert sens.episode_output(df.drop(columns="limit_state")) == "success"


def test_episode_delta_ranks_the_driver_first():
    r = sens.episode_indices(synthetic_episodes())
    assert list(r["input"][:2]) == ["p_a", "p_b"] and set(r["ranked_by"]) == {"delta"}
    by = r.set_index("input")
    assert by.loc["p_a", "delta"] > 2 * by.loc["p_b", "delta"] > 0
    assert by.loc["p_a", "above_dummy"] and by.loc["p_b", "above_dummy"] and not by.loc["p_c", "above_dummy"]
    # p_c does nothing: its delta is within the intervals of the dummy's.
    d = by.loc[sens.DUMMY]
    assert abs(by.loc["p_c", "delta"] - d["delta"]) < 2 * (d["delta_conf"] + by.loc["p_c", "delta_conf"])
    assert (r[["S1_conf", "rbd_fast_S1_conf", "delta_conf"]] > 0).all().all()
    assert list(by.loc[["p_a", "p_b"], "pawn_median"].rank(ascending=False)) == [1, 2]
    pd.testing.assert_frame_equal(r, sens.episode_indices(synthetic_episodes()))  # seeded


def test_episode_indices_fall_back_to_success_and_screen_delta():
    df = synthetic_episodes().drop(columns="limit_state")
    r = sens.episode_indices(df)
    assert r["output"].iloc[0] == "success" and set(r["ranked_by"]) == {"S1"}
    assert r["delta"].isna().all() and "0/1 outcome" in r["note"].iloc[0]
    assert list(r["input"][:2]) == ["p_a", "p_b"]
    # Only the inputs with the largest PAWN index get the costly delta.
    r = sens.episode_indices(synthetic_episodes(), max_delta_inputs=1)
    assert r["input"].iloc[0] == "p_a" and r["delta"].notna().sum() == 2  # p_a and the dummy
    assert (r.loc[r["delta"].isna(), "ranked_by"] == "pawn_median (no delta)").all()
    assert sens.episode_indices(df.assign(success=True)).empty  # nothing varies: nothing to rank


# -- the report of a Saltelli study --------------------------------------------------------

def synthetic_point(point: int, n: int, rate: float, rng) -> pd.DataFrame:
    """Outcome rows of one point: ``n`` episodes, about ``rate`` of them succeeding."""
    success = rng.random(n) < rate
    df = pd.DataFrame({
        "seed": 3, "point": point, "episode": np.arange(n, dtype=np.int32), "install": np.repeat([1, 2], n // 2),
        "scenario": "direct", "success": success, "failure": np.where(success, "none", "capture_miss_y"),
        "interventions_confirm": np.int32(0), "interventions_manual_id": np.int32(0),
        "interventions_assist": np.int32(0), "interventions_abort": np.int32(0), "search_steps": np.int32(0),
        "approach_steps": np.int32(4), "robot_time_s": 30.0 + rng.normal(size=n),
        "p_robot_bias_0": rng.normal(size=n), "p_robot_bias_1": rng.normal(size=n)})
    df["limit_state"] = np.where(success, 0.1, -0.1) + 0.5 * df["p_robot_bias_0"]
    return df


def test_report_of_a_saltelli_study_shows_the_sobol_indices(tmp_path):
    root = tmp_path / "results"
    study = load_study(write(tmp_path, HEAD + '[sweep]\nmethod = "saltelli"\npoints = 16\n[sweep.factors]\n'
                                              'robot_bias_sigma = { low = 0.0, high = 0.01 }\n'
                                              'vap_arrival_sigma = { low = 0.001, high = 0.005 }\n'))
    points = study.points()
    store = ResultStore.create(root, study.name, "synthetic", len(points), 1, 100)
    rng = np.random.default_rng(0)
    for i, p in enumerate(points):
        # Success falls with the robot bias only: vap_arrival_sigma does nothing.
        store.write_part(i, 0, synthetic_point(i, 100, 1.0 - 80.0 * p["robot_bias_sigma"], rng))
    (root / "study.toml").write_text(study.to_toml(), encoding="utf-8")

    written = build_report(root, tmp_path / "rep")
    for rel in ("tables/sobol.csv", "tables/sobol_second_order.md", "tables/episode_drivers.csv",
                "figures/sobol_indices.png", "figures/episode_drivers.png"):
        assert rel in written, rel
    assert "tables/sensitivity.csv" not in written  # the binned estimator is for the other sweeps
    sobol = pd.read_csv(written["tables/sobol.csv"])
    so = sobol.set_index(["output", "factor"])
    assert so.loc[("success_pct", "robot_bias_sigma"), "S1"] > 0.5
    assert so.loc[("success_pct", "vap_arrival_sigma"), "ST"] < 0.2
    assert 0 < so.loc[("success_pct", "robot_bias_sigma"), "noise_share"] < 0.5
    assert "limit_state_mean" in set(sobol["output"])
    second = pd.read_csv(written["tables/sobol_second_order.csv"])
    assert list(second["factor_1"].unique()) == ["robot_bias_sigma"]
    assert pd.read_csv(written["tables/episode_drivers.csv"])["input"].iloc[0] == "p_robot_bias_0"
    md = Path(written["report.md"]).read_text(encoding="utf-8")
    assert "## Sobol' indices (Saltelli design)" in md and "S1 ± 95 %" in md and " ± " in md
    assert "## What drives the episode outcome" in md and sens.DUMMY in md

    # A run that lost points cannot be analysed: the report says so instead.
    part = tmp_path / "partial"
    store = ResultStore.create(part, study.name, "synthetic", len(points), 1, 100)
    for i in range(5):
        store.write_part(i, 0, synthetic_point(i, 100, 0.9, rng))
    (part / "study.toml").write_text(study.to_toml(), encoding="utf-8")
    run = load_run(part, allow_partial=True)
    assert "sobol" not in report_tables(run)
    assert any("Saltelli design is incomplete (5 of 96 points" in n for n in run.notes)
