"""[rare_event] studies: the table's validation, and one simulator case against brute force.

The simulator case is install 69 (a "less" install whose beam passes a
pre-installed strut with 0.24 in of nominal clearance) with collision stops
failing at once: failures are common enough (a few per hundred) that 204 plain
episodes bound them, and subset simulation must agree with that bound.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from asal_batch.rare_event.result import clopper_pearson
from asal_batch.study import StudyError, load_study
from asal_batch.study.sweep import point_configs
from asal_batch.study.rare import RareEvent, estimate, parse_rare_event, rare_report, run_rare_event

STUDY = """\
[study]
name = "rare"
seed = 0
episodes = 1
installs = "69"

[config]
collision_recovery = "abort"

[rare_event]
{rare}
"""


def write(tmp_path, rare: str):
    path = tmp_path / "rare.toml"
    path.write_text(STUDY.format(rare=rare), encoding="utf-8")
    return path


@pytest.mark.parametrize("rare, expected", [
    ('method = "importance"', "not a rare-event method"),
    ("p0 = 0.7", "p0 = 0.7"),
    ("episodes_per_level = 5", "episodes_per_level = 5"),
    ("max_levels = 0", "max_levels = 0"),
    ("episodes_per_level = 100000000000000000000", "from 10 to 1000000"),
    ("levels = 3", "unknown key 'levels'"),
    ('installs = "500"', "installs = '500'"),
    ("episodes_per_level = 10\np0 = 0.05", "at least 1"),
    ("episodes_per_level = 204\np0 = 0.1", "whole number"),
])
def test_bad_rare_event_table_is_named(tmp_path, rare, expected):
    with pytest.raises(StudyError, match="rare_event") as info:
        load_study(write(tmp_path, rare))
    assert expected in str(info.value)


def test_rare_event_table_round_trips(tmp_path):
    study = load_study(write(tmp_path, 'method = "cross_entropy"\ninstalls = "69,73"\np0 = 0.2\n'
                                       "episodes_per_level = 300\nmax_levels = 4\nfinal_episodes = 500"))
    assert study.rare_event == RareEvent("cross_entropy", "69,73", 0.2, 300, 4, 500)
    again = tmp_path / "again.toml"
    again.write_text(study.to_toml(), encoding="utf-8")
    assert load_study(again).rare_event == study.rare_event
    assert parse_rare_event({}, "x") == RareEvent()


def test_subset_simulation_agrees_with_brute_force_on_a_common_failure(tmp_path, plan, runner):
    """Seed 0. Brute force: 204 plain episodes of install 69 (their Clopper-Pearson 95 %
    interval); subset simulation with 200 episodes a level must overlap it, and its
    failing episodes must be failures of the simulator (limit_state < 0)."""
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import run_episodes

    cfg = EpisodeConfig(collision_recovery="abort")
    brute = run_episodes(plan, cfg, [69], 204, seed=0, batch_size=204, runner=runner)
    k = int((~brute.success).sum())
    lo, hi = clopper_pearson(k, len(brute), 0.95)
    assert 0 < k < 60, k  # common enough to count, rare enough that the method has a level to climb
    study = load_study(write(tmp_path, 'episodes_per_level = 200\np0 = 0.1\nmax_levels = 4\ninstalls = "69,73"'))
    out = tmp_path / "out"
    # Every call padded to the 204 episodes of the brute-force run: no new compile of the
    # approach and the grasp.
    res = run_rare_event(study, out, resume=False, log=lambda _: None, progress=False, batch_shapes=(204,))
    row = res["table"].iloc[0]
    # Install 73 ran in lockstep with 69 (their Markov steps shared batches); 69's estimate is
    # exactly the one it gets alone.
    assert list(res["table"].install) == [69, 73]
    alone, _ = estimate(runner, point_configs(study)[0], study.rare_event, 69, study.seed, 0, study.backend, (204,))
    assert (alone.p_fail, alone.cov, alone.evaluations) == (row.p_fail, row["cov"], row.episodes)
    assert row.reached and row.install == 69
    assert row.ci_low <= hi and row.ci_high >= lo, (row.p_fail, row.ci_low, row.ci_high, k, lo, hi)
    fails = pd.read_parquet(out / "rare_failures.parquet")
    assert len(fails) > 0 and (fails.limit_state < 0).all() and not fails.success.any()
    assert any(c.startswith("u_") for c in fails.columns)
    levels = pd.read_csv(out / "rare_levels.csv")
    for _, lv in levels.groupby("install"):
        assert lv.threshold.iloc[-1] == 0.0 and np.all(np.diff(lv.threshold) < 0)
    # Resume: nothing to run again, the same table.
    again = run_rare_event(study, out, resume=True, log=lambda _: None, progress=False, batch_shapes=(204,))
    pd.testing.assert_frame_equal(again["table"], res["table"])
    report = rare_report(out)["report.md"]
    assert "| 69 |" in open(report, encoding="utf-8").read()
