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
from scipy import stats

from asal_batch import cli
from asal_batch.study import sensitivity as sens
from asal_batch.study.config import load_study
from asal_batch.study.report import figures as report_figures
from asal_batch.study.report import tables as report_table_module
from asal_batch.study.report.data import factor_label, failure_probability, mean_interval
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
FIGURES = ("failure_workload_vs_vee_groove_width_in", "failure_workload_vs_lighting",
           "heatmap_vee_groove_width_in__lighting",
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


def _exact_interval(k: int, n: int) -> tuple[float, float]:
    """Clopper-Pearson from the beta quantiles, written out here independently of the package."""
    lo = 0.0 if k == 0 else stats.beta.ppf(0.025, k, n - k + 1)
    hi = 1.0 if k == n else stats.beta.ppf(0.975, k + 1, n - k)
    return lo, hi


def test_success_per_point_carries_failure_probability_and_workload(report):
    _, out = report
    t = pd.read_csv(out / "tables/success_by_point.csv")
    n = 40
    for row in t.itertuples():
        k = n - row.successes
        lo, hi = _exact_interval(k, n)
        assert row.failures == k
        assert row.p_fail == pytest.approx(k / n)
        assert (row.p_fail_ci_low, row.p_fail_ci_high) == pytest.approx((lo, hi), abs=1e-12)
        assert row.p_fail_upper == pytest.approx(stats.beta.ppf(0.95, k + 1, n - k), abs=1e-12)
    # Point 3 never failed: the rule of three, 1 - 0.05^(1/n) one-sided, 1 - 0.025^(1/n) two-sided.
    assert t.loc[3, "p_fail_upper"] == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    assert t.loc[3, "p_fail_ci_high"] == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
    # One confirmation in each point's 40 episodes; robot time 30 s + the install (1-4), 10 of each.
    confirm = np.r_[0.0, 1.0, np.zeros(38)]
    time = 30.0 + np.repeat(INSTALLS, EPISODES).astype(float)
    for values, col, lo_col, hi_col in ((confirm, "interventions_per_episode", "interventions_ci_low",
                                         "interventions_ci_high"),
                                        (time, "robot_time_mean_s", "robot_time_ci_low_s", "robot_time_ci_high_s")):
        half = stats.t.ppf(0.975, n - 1) * values.std(ddof=1) / math.sqrt(n)
        assert np.allclose(t[col], values.mean())
        assert np.allclose(t[hi_col], values.mean() + half)
        # Counts are clipped at zero; 1/40 - half is below it.
        assert np.allclose(t[lo_col], max(values.mean() - half, 0.0) if col.startswith("interventions")
                           else values.mean() - half)
    md = (out / "tables/success_by_point.md").read_text(encoding="utf-8")
    head = md.splitlines()[2]
    for col in (report_table_module.P_FAIL_COLUMN, report_table_module.INTERVENTIONS_COLUMN,
                report_table_module.ROBOT_TIME_COLUMN):
        assert col in head
    assert f"| 0 [0, {1 - 0.025 ** (1 / n):.2g}] |" in md  # point 3
    assert f"| 0.5 [{_exact_interval(20, 40)[0]:.2g}, {_exact_interval(20, 40)[1]:.2g}] |" in md  # point 0
    assert f"| 32.5 [{32.5 - stats.t.ppf(0.975, 39) * time.std(ddof=1) / math.sqrt(40):.1f}, " in md
    scen = pd.read_csv(out / "tables/success_by_scenario.csv")
    single = scen[(scen["point"] == 0) & (scen["scenario"] == "single")].iloc[0]
    # Install 4 (single) holds episodes 30-39 of point 0, which fail below episode 20: none failed.
    assert (single.failures, single.p_fail) == (0, 0.0)
    assert single.p_fail_ci_high == pytest.approx(1 - 0.025 ** (1 / 10), rel=1e-9)


def test_failure_plot_values_bound_the_points_without_failures():
    t = pd.DataFrame([failure_probability(k, n) for k, n in ((0, 40), (3, 40), (40, 40), (0, 1000))])
    v = report_figures.failure_plot_values(t)
    # No failure: no point (log 0 is off the axis) but the one-sided 95 % bound, about 3/n.
    assert np.isnan(v.loc[[0, 3], "y"]).all() and np.isnan(v.loc[[0, 3], ["err_low", "err_high"]]).all().all()
    assert v.loc[0, "bound"] == pytest.approx(1 - 0.05 ** (1 / 40))
    assert v.loc[3, "bound"] == pytest.approx(1 - 0.05 ** (1 / 1000)) and 2.9e-3 < v.loc[3, "bound"] < 3.1e-3
    # Failures: the point and its exact interval as distances, no bound.
    lo, hi = _exact_interval(3, 40)
    assert v.loc[1, "y"] == pytest.approx(3 / 40)
    assert (v.loc[1, "err_low"], v.loc[1, "err_high"]) == pytest.approx((3 / 40 - lo, hi - 3 / 40))
    assert (v.loc[2, "y"], v.loc[2, "err_high"]) == (1.0, 0.0)
    assert np.isnan(v.loc[[1, 2], "bound"]).all()
    drawn = np.r_[v["y"].dropna(), v["bound"].dropna(), (v["y"] - v["err_low"]).dropna()]
    assert (drawn > 0).all()  # everything a log axis is given lies on it


def test_mean_interval_of_counts():
    # All zero: the t interval would have no width; the exact Poisson bound of a zero total.
    m, lo, hi = mean_interval(np.zeros(50), counts=True)
    assert (m, lo) == (0.0, 0.0) and hi == pytest.approx(stats.chi2.ppf(0.975, 2) / 2 / 50)
    assert hi == pytest.approx(-math.log(0.025) / 50)
    m, lo, hi = mean_interval(np.zeros(50))  # not counts: a plain t interval
    assert (m, lo, hi) == (0.0, 0.0, 0.0)
    v = np.array([1.0, 2.0, 3.0, 6.0])
    half = stats.t.ppf(0.975, 3) * v.std(ddof=1) / 2
    assert mean_interval(v) == pytest.approx((3.0, 3.0 - half, 3.0 + half))
    assert mean_interval(v, counts=True)[1] == 0.0  # 3 - half < 0: a count is not negative
    assert all(math.isnan(x) for x in mean_interval([])) and math.isnan(mean_interval([2.0])[1])


def test_factor_figure_draws_failure_on_a_log_axis_beside_the_workload(results, tmp_path):
    run = load_run(results)
    points = report_tables(run)["success_by_point"]
    fig = report_figures._fig_factor(run, points, "vee_groove_width_in", tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    ax_p, ax_i, ax_t = fig.axes
    assert ax_p.get_yscale() == "log" and ax_i.get_yscale() == "linear"
    assert "P(failure)" in ax_p.get_ylabel() and "interventions" in ax_i.get_ylabel()
    assert "[s]" in ax_t.get_ylabel() and ax_p.get_xlabel() == "vee_groove_width_in [in]"
    ys = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax_p.get_lines()])
    ys = ys[np.isfinite(ys)]
    assert (ys > 0).all()  # no point at 0 on the log axis
    # Point 3 (groove 0.5, variable) did not fail: its bound is drawn as a hollow downward triangle.
    bound = 1 - 0.05 ** (1 / 40)
    marks = [line for line in ax_p.get_lines() if line.get_marker() == "v"]
    assert len(marks) == 1 and np.allclose(marks[0].get_ydata(), [bound])
    assert "upper bound" in " ".join(t.get_text() for t in ax_p.get_legend().get_texts())
    # The workload panels: one confirmation in 40 episodes and 32.5 s at every point.
    for ax, value in ((ax_i, 1 / 40), (ax_t, 32.5)):
        series = [c.lines[0].get_ydata() for c in ax.containers]  # the data line of each errorbar
        assert len(series) == 2 and np.allclose(np.concatenate(series), value)


def test_factor_figure_pools_the_other_factors_of_a_large_grid(results, tmp_path, monkeypatch):
    run = load_run(results)
    points = report_tables(run)["success_by_point"]
    monkeypatch.setattr(report_figures, "MAX_SERIES", 1)  # 2 lighting values are now too many series
    title, series = report_figures._factor_series(run, points, "vee_groove_width_in")
    assert title == "pooled over the other factors" and len(series) == 1
    pooled = series[0][1].set_index("vee_groove_width_in")
    # Groove 0.3: points 0 and 1 (20 + 5 failures of 80); 0.5: points 2 and 3 (2 + 0).
    assert list(pooled["failures"]) == [25, 2] and list(pooled["episodes"]) == [80, 80]
    assert (pooled.loc[0.3, "p_fail_ci_low"], pooled.loc[0.3, "p_fail_ci_high"]) == \
        pytest.approx(_exact_interval(25, 80), abs=1e-12)
    fig = report_figures._fig_factor(run, points, "vee_groove_width_in", tmp_path / "pooled.png")
    assert "pooled over the other factors" in fig.get_suptitle()


def test_heatmap_colours_failure_on_a_log_scale(results, tmp_path):
    from matplotlib.colors import LogNorm

    run = load_run(results)
    points = report_tables(run)["success_by_point"]
    rows, cols, cells = report_figures.heatmap_cells(run, points, "vee_groove_width_in", "lighting")
    assert (rows, cols) == ([0.3, 0.5], ["fixed", "variable"])
    assert [[c["failures"] for c in r] for r in cells] == [[20, 5], [2, 0]]
    fig = report_figures._fig_heatmap(run, points, "vee_groove_width_in", "lighting", tmp_path / "h.png")
    ax_p = fig.axes[0]
    norm = ax_p.images[0].norm
    assert isinstance(norm, LogNorm)
    # The colour range runs from the zero-failure cell's bound up to the worst rate, 20/40.
    assert norm.vmax == pytest.approx(0.5) and norm.vmin == pytest.approx(2 / 40)
    texts = [t.get_text() for t in ax_p.texts]
    assert f"0 of 40\n< {1 - 0.05 ** (1 / 40):.2g}" in texts and any(t.startswith("0.5\n[") for t in texts)
    assert len(ax_p.patches) == 1  # the zero-failure cell is hatched, not coloured
    time_texts = [t.get_text() for t in fig.axes[2].texts]
    assert len(time_texts) == 4 and all(t.startswith("32.5\n") for t in time_texts)


def test_factor_labels_carry_the_unit_the_name_gives():
    assert factor_label("camera_mount_sigma") == "camera_mount_sigma [m]"
    assert factor_label("dot_position_sigma_in") == "dot_position_sigma_in [in]"
    assert factor_label("search_roll_limit_deg") == "search_roll_limit_deg [deg]"
    assert factor_label("turn_rate_deg") == "turn_rate_deg [deg/s]"
    assert factor_label("lighting") == "lighting" and factor_label("lamp_failure_prob") == "lamp_failure_prob"


def test_noise_of_a_point_mean_counts_only_the_spread_within_installs(results):
    df = load_run(results).df
    noise = report_table_module._noise_variances(df, ["robot_time_mean_s", "success_pct"])
    # Robot time is 30 s + the install: fixed by the design, no noise at all.
    assert noise["robot_time_mean_s"] == 0.0
    expected = []
    for _, g in df.groupby("point"):
        s = 100.0 * g["success"].astype(float)
        expected.append(sum(len(x) * x.var(ddof=1) for _, x in s.groupby(g["install"])) / len(g) ** 2)
    assert noise["success_pct"] == pytest.approx(float(np.mean(expected)))
    # One episode per install: the spread within is unknown, the plain var / n stands in.
    one = df[df["episode"] % EPISODES == 0]
    plain = np.mean([g["robot_time_s"].var(ddof=1) / len(g) for _, g in one.groupby("point")])
    assert report_table_module._noise_variances(one, ["robot_time_mean_s"])["robot_time_mean_s"] == \
        pytest.approx(plain)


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
