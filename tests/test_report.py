"""``asal-batch report``: tables, figures, paper comparison and sensitivity indices.

The results directory is synthetic: parts and a manifest written with the real
:class:`~asal_batch.study.store.ResultStore` and a ``study.toml`` that
:func:`~asal_batch.study.config.load_study` accepts, but outcome rows made up here
with known counts, so no simulator runs and every expected number is known.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math

import numpy as np
import pandas as pd
import pytest

from asal_batch import cli
from asal_batch.study import sensitivity as sens
from asal_batch.study.config import load_study
from asal_batch.study.report import (
    add_report_arguments,
    build_report,
    capture_errors,
    load_run,
    report_tables,
    run_report,
)
from asal_batch.study.store import ResultStore, StoreError

Z95 = 1.959963984540054
EPISODES = 10  # per install
INSTALLS = (1, 2, 3, 4)
#: Successes of each point (of 40): margin 0.1 fails more than margin 0.25.
SUCCESSES = (20, 35, 38, 40)
GROOVES = (0.3, 0.3, 0.5, 0.5)
#: The Y half-width the contact physics gives each groove (asal-batch capture-zone: w / 2 + 0.004 in).
ZONE_Y = {w: 0.5 * w for w in GROOVES}
#: |capture error| per axis on the left fingers of every capture [in].
ERR_L = {"x": 0.1, "y": 0.08, "z": 0.2}

STUDY = """\
[study]
name = "synthetic"
seed = 0
episodes = 10
installs = "1-4"
batch_size = 40

[sweep]
method = "grid"

[sweep.factors]
vee_groove_width_in = [0.3, 0.5]
lighting = ["fixed", "variable"]
"""


def synthetic_point(point: int, successes: int, fixed_lighting: bool) -> pd.DataFrame:
    """The outcome rows of one point: 40 episodes, the first ``40 - successes`` failing."""
    n = len(INSTALLS) * EPISODES
    install = np.repeat(INSTALLS, EPISODES)
    episode = np.arange(n)
    success = episode >= n - successes
    failure = np.where(success, "none", "capture_miss_y").astype(object)
    # Episode 0 failed before any finger closed: the grasp state keeps its zeros.
    failure[0] = "target_not_found" if not success[0] else failure[0]
    single = install == 4
    df = pd.DataFrame({
        "seed": 0, "point": point, "episode": episode.astype(np.int32), "install": install,
        "scenario": np.where(single, "single", "direct"), "success": success, "failure": failure,
        "interventions_confirm": (episode == 1).astype(np.int32), "interventions_manual_id": np.int32(0),
        "interventions_assist": np.int32(0), "interventions_abort": np.int32(0),
        "search_steps": np.int32(0), "approach_steps": np.int32(4),
        "needed_search": episode % 10 == 5, "search_found": episode % 10 == 5, "wrong_target": False,
    })
    for a in "xyz":
        left = np.full(n, ERR_L[a])
        right = np.where(single, np.nan, -0.5 * ERR_L[a])  # a single install has no right receptacle
        df[f"capture_err_{a}_l_in"] = left
        df[f"capture_err_{a}_r_in"] = right
    if not success[0]:
        for a in "xyz":
            df.loc[0, [f"capture_err_{a}_l_in", f"capture_err_{a}_r_in"]] = 0.0
    df["misalignment_l_deg"] = 0.5
    df["misalignment_r_deg"] = np.where(single, np.nan, 0.4)
    df["peak_wrist_torque_nm"] = 1.0
    df["robot_time_s"] = 30.0 + install
    df["images"] = np.int32(10)
    for a in "xyz":
        df[f"within_{a}"] = np.int32(10)
    df["angle_off_5deg"] = np.int32(9)
    df["in_view"] = np.int32(10)
    df["id_fail_below_8in"] = np.int32(3 if fixed_lighting else 0)
    df["id_fail_above_8in"] = np.int32(0)
    df["collided"] = False
    df["attempts"] = 1
    return df


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """A complete synthetic results directory of a 2 x 2 grid sweep."""
    root = tmp_path_factory.mktemp("report") / "results"
    src = root.parent / "synthetic.toml"
    src.write_text(STUDY, encoding="utf-8")
    study = load_study(src)
    points = study.points()
    assert [p["vee_groove_width_in"] for p in points] == list(GROOVES)
    store = ResultStore.create(root, study.name, "synthetic", len(points), 1, len(INSTALLS) * EPISODES)
    for i, (over, k) in enumerate(zip(points, SUCCESSES)):
        store.write_part(i, 0, synthetic_point(i, k, over["lighting"] == "fixed"))
    (root / "study.toml").write_text(study.to_toml(), encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def report(results):
    """The report of :func:`results`, built once: ``(written, out_dir)``."""
    out = results.parent / "rep"
    return build_report(results, out), out


TABLES = ("success_by_point", "success_by_scenario", "installs", "failures", "interventions", "robot_time",
          "capture_margins", "paper_comparison", "sensitivity")
FIGURES = ("success_vs_vee_groove_width_in", "success_vs_lighting", "heatmap_vee_groove_width_in__lighting",
           "success_by_scenario", "capture_margin", "capture_consumption", "sensitivity")


def test_report_writes_every_file(report):
    written, out = report
    expected = {"report.md"} | {f"tables/{t}.{ext}" for t in TABLES for ext in ("csv", "md")} | \
        {f"figures/{f}.png" for f in FIGURES}
    assert expected <= set(written), sorted(expected - set(written))
    for rel, path in written.items():
        assert path == str(out / rel)
        assert (out / rel).stat().st_size > 0, rel
    for f in FIGURES:
        assert (out / f"figures/{f}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "report.md").read_text(encoding="utf-8")
    for f in FIGURES:
        assert f"(figures/{f}.png)" in text
    assert "load_results(" in text  # the one call that loads the data into pandas
    # Installs 1-4 are not the whole truss: no truss table, and the paper row says so.
    assert "tables/truss.csv" not in written


def test_success_per_point_has_the_wilson_intervals_of_the_counts(report):
    _, out = report
    t = pd.read_csv(out / "tables/success_by_point.csv")
    assert list(t["successes"]) == list(SUCCESSES)
    assert list(t["episodes"]) == [40] * 4
    assert list(t["vee_groove_width_in"]) == list(GROOVES)
    assert list(t["lighting"]) == ["fixed", "variable", "fixed", "variable"]
    # Closed forms of the Wilson bounds: k = n gives [n / (n + z^2), 1]; k = n/2 is symmetric
    # about 1/2 with half-width z sqrt(n/4 + z^2/4) / (n + z^2).
    n, z2 = 40, Z95 ** 2
    half = Z95 * math.sqrt(n / 4 + z2 / 4) / (n + z2)
    expected = {20: (0.5 - half, 0.5 + half), 40: (n / (n + z2), 1.0),
                35: (0.738879, 0.945405)}  # 35/40 from the score formula by hand
    for _, row in t.iterrows():
        if row.successes in expected:
            lo, hi = expected[row.successes]
            assert row.ci_low_pct == pytest.approx(100 * lo, abs=1e-3)
            assert row.ci_high_pct == pytest.approx(100 * hi, abs=1e-3)
    assert t.loc[0, "success_pct"] == pytest.approx(50.0)
    assert t.loc[0, "confirm_per_episode"] == pytest.approx(1 / 40)


def test_capture_margins_are_measured_against_each_points_margin(report):
    _, out = report
    m = pd.read_csv(out / "tables/capture_margins.csv")
    y = m[(m["axis"] == "y") & (m["scenario"] == "all")].set_index("point")
    # The margin of each point is the physics' zone for its groove, within the 0.0016 scaled
    # (0.0004 in) resolution of its table and the 0.004 in the blade's bevel adds.
    assert np.allclose(y["margin_in"], [ZONE_Y[w] for w in GROOVES], atol=0.006)
    assert np.allclose(y["p997_abs_err_in"], ERR_L["y"])
    assert np.allclose(y["p997_over_margin"], ERR_L["y"] / y["margin_in"])
    # 40 left + 30 right fingers closed per point, less the two of episode 0 of the
    # points where it failed before the grasp (points 0-2; point 3 has no failure).
    assert list(y["captures"]) == [68, 68, 68, 70]
    assert list(m.loc[m["axis"] == "x", "paper_margin_in"].unique()) == [0.55]


def test_capture_errors_skip_sides_that_never_closed():
    df = synthetic_point(0, 20, True)
    e = capture_errors(df)
    assert len(e) == 40 + 30 - 2
    assert (e[["x", "y", "z"]] > 0).all().all()
    assert set(e["side"]) == {"l", "r"}


def test_failure_and_install_tables(report):
    _, out = report
    f = pd.read_csv(out / "tables/failures.csv")
    total = f[f["scenario"] == "all"].groupby("point")["count"].sum()
    assert total.to_dict() == {p: 40 - k for p, k in enumerate(SUCCESSES) if k < 40}
    ins = pd.read_csv(out / "tables/installs.csv")
    assert len(ins) == 4 * len(INSTALLS)
    worst = ins.sort_values("success_pct").iloc[0]
    assert (worst.point, worst.install, worst.successes) == (0, 1, 0)
    md = (out / "tables/installs.md").read_text(encoding="utf-8")
    assert md.startswith("# Weakest installs") and "| 0 |" in md


def test_paper_comparison_rows(report):
    _, out = report
    pc = pd.read_csv(out / "tables/paper_comparison.csv").set_index("claim")
    assert set(pc["agreement"]) <= {"consistent", "differs", "n/a in this run", "consistent (input)",
                                    "differs (input)"}
    # Point 3 (margin 0.25, variable lighting) is the EpisodeConfig default, the paper's laboratory.
    assert "point 3" in pc.loc["installations succeed", "basis"]
    assert pc.loc["installations succeed", "agreement"] == "consistent"
    assert pc.loc["translation estimates within +/-0.25 in on all three axes", "agreement"] == "consistent"
    assert pc.loc["the search finds the second target", "agreement"] == "consistent"
    assert pc.loc["fixed lighting fails identification at close range", "agreement"] == "consistent"
    assert pc.loc["12 mm lens chosen for X accuracy", "agreement"] == "n/a in this run"
    assert pc.loc["whole truss assembled", "agreement"] == "n/a in this run"
    assert pc.loc["capture zones", "agreement"] == "consistent"  # the physics' zone within 15 %
    for row in pc.itertuples():
        assert row.section.startswith("§")


def test_sensitivity_table_of_the_grid(report):
    _, out = report
    s = pd.read_csv(out / "tables/sensitivity.csv")
    succ = s[s["output"] == "success_pct"].set_index("factor")
    # Grid levels are the classes: two each.
    assert list(succ["classes"]) == [2, 2]
    assert succ.loc["vee_groove_width_in", "S1_raw"] > succ.loc["lighting", "S1_raw"]


def test_sensitivity_recovers_a_known_dependence():
    """Y = f(x1) + noise with x2 irrelevant, and an additive model with known indices.

    Tolerances: at n = 600 the binned estimate of an index scatters by about 0.02 and
    the chance level of an irrelevant factor is about 0.02; at n = 3000 the additive
    indices (0.8, 0.2 exactly) are within 0.03.
    """
    rng = np.random.default_rng(0)
    n = 600
    x1, x2 = rng.random(n), rng.random(n)
    y = np.sin(np.pi * x1) + 0.05 * rng.normal(size=n)  # non-monotone: invisible to a linear fit
    s1 = sens.first_order_index(x1, y)
    s2 = sens.first_order_index(x2, y)
    assert s1 > 0.8 and s2 < 0.1
    chance, p = sens.permutation_test(x2, y)
    assert s2 < chance < s1 and p > 0.05
    assert sens.permutation_test(x1, y)[1] < 0.001
    # The raw correlation ratio carries the chance share the correction removes.
    assert sens.first_order_index(x2, y, bias_correct=False) > s2
    src, r2 = sens.standardized_regression_coefficients(pd.DataFrame({"x1": x1, "x2": x2}), y)
    assert r2 < 0.1 and abs(src["x1"]) < 0.2  # why SRC alone would miss it

    n = 3000
    x1, x2, x3 = rng.random(n), rng.random(n), rng.random(n)
    y = x1 + 0.5 * x2  # Var: 1/12 and 1/48, so S1 = 0.8, S2 = 0.2
    table = sens.sensitivity_table(pd.DataFrame({"a": x1, "b": x2, "c": x3, "y": y}), ["a", "b", "c"],
                                   ["y"]).set_index("factor")
    assert table.loc["a", "S1"] == pytest.approx(0.8, abs=0.03)
    assert table.loc["b", "S1"] == pytest.approx(0.2, abs=0.03)
    assert table.loc["c", "S1"] < 0.02
    assert table.loc["a", "SRC2"] == pytest.approx(0.8, abs=0.02)
    assert table.loc["a", "R2"] == pytest.approx(1.0, abs=1e-9)
    assert bool(table.loc["a", "above_chance"]) and not bool(table.loc["c", "above_chance"])

    # A categorical factor: each level is a class.
    level = rng.integers(0, 3, 300)
    y = np.array([0.0, 1.0, 3.0])[level] + 0.1 * rng.normal(size=300)
    assert sens.first_order_index(np.array(["lo", "mid", "hi"])[level], y) > 0.95


def test_sensitivity_is_undefined_for_a_constant_output():
    pts = pd.DataFrame({"a": [0.1, 0.2, 0.3, 0.4], "y": [100.0] * 4})
    t = sens.sensitivity_table(pts, ["a"], ["y"])
    assert math.isnan(t.loc[0, "S1"]) and t.loc[0, "note"] == "output does not vary across the points"
    assert math.isnan(sens.first_order_index(pts["a"], pts["y"]))
    with pytest.raises(ValueError, match="length|values"):
        sens.first_order_index([1, 2, 3], [1.0, 2.0])


def test_bad_results_dir_gives_a_clear_error(tmp_path):
    with pytest.raises(StoreError, match="does not exist"):
        build_report(tmp_path / "nowhere")
    with pytest.raises(StoreError, match="manifest.json"):
        build_report(tmp_path)
    with pytest.raises(ValueError, match="format"):
        build_report(tmp_path, fmt="jpg")

    # Through the command line: one line, exit code 2. Only this subcommand is kept in
    # the table, so that the test does not depend on the other subcommands' modules.
    p = argparse.ArgumentParser()
    add_report_arguments(p)
    args = p.parse_args([str(tmp_path / "nowhere"), "--format", "svg"])
    assert (args.fmt, args.out, args.partial) == ("svg", None, False)
    with pytest.raises(StoreError):
        run_report(args)
    entry = cli.Subcommand(help="report", add_arguments=add_report_arguments, run=run_report)
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err):
        mp.setattr(cli, "SUBCOMMANDS", {"report": entry})
        code = cli.main(["report", str(tmp_path / "nowhere")])
    assert code == cli.EXIT_USAGE
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and "does not exist" in lines[0]


def test_incomplete_run_needs_partial(tmp_path):
    root = tmp_path / "partial"
    store = ResultStore.create(root, "synthetic", "synthetic", 2, 1, 40)
    store.write_part(0, 0, synthetic_point(0, 30, True))
    with pytest.raises(StoreError, match="--partial"):
        load_run(root)
    run = load_run(root, allow_partial=True)
    assert any("incomplete" in n for n in run.notes) and any("study.toml" in n for n in run.notes)
    tables = report_tables(run)  # no study.toml: no factors, the paper's margins
    assert list(tables["success_by_point"]["successes"]) == [30]
    assert "sensitivity" not in tables
