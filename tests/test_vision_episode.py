"""Episodes with the rendered ``vision`` sensor, and ``asal-batch replay``.

Few episodes (rendering runs one image at a time): install 5 (``less``, two
receptacles, a far-side target in the left camera's view) at the paper's
laboratory, and the same install with the fixed light level that suits 12 in.
Seeds: study seed 0, episode indices as in the runs. Tolerances: 0.05 in across
the line of sight on every position the pipeline reports (the brief's
clean-image figure; renders here carry CCD noise and the episode's errors), and
the paper's +/-0.25 in (§3) along it: the episode's dot placement errors (0.01 in
per dot) scale the pattern, which a planar pose reads as range (about 0.06 in at
12 in, one sigma); and the issue's bleeding claim at 5.75 in.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.episode import EpisodeConfig

INSTALL = 5
POS_TOL_IN = 0.05
RANGE_TOL_IN = 0.25


def _vision(plan, runner, cfg, episodes=1):
    from asal_batch.vision.episodes import run_vision_episodes

    records: dict = {}
    df = run_vision_episodes(plan, cfg, [INSTALL], episodes, seed=0, runner=runner, records=records)
    return df, records


@pytest.fixture(scope="module")
def variable_run(plan, runner):
    return _vision(plan, runner, EpisodeConfig())


@pytest.fixture(scope="module")
def fixed_run(plan, runner):
    return _vision(plan, runner, EpisodeConfig(lighting="fixed", fixed_intensity=1.0))


def test_vision_episode_installs_with_accurate_estimates(variable_run, runner, plan):
    """Variable light: every image of the own target is identified from 12 in to 5.75 in,
    every estimate is within 0.05 in of the truth, and the strut is installed."""
    df, records = variable_run
    row = df.iloc[0]
    assert row.success and row.failure == "none" and row.sensor == "vision"
    recs = records[0]
    ranges = sorted({round(r.range_in, 2) for r in recs})
    assert ranges[0] == pytest.approx(C.POSE_E_RANGE_IN, abs=0.01) and ranges[-1] == pytest.approx(C.VAP_RANGE_IN)
    for r in recs:
        assert r.result.ok, f"tick {r.tick} cam {r.side} at {r.range_in:.2f} in: {r.result.status}"
        err = np.abs(r.result.position - r.truth_cam) / C.INCH
        assert err[0] < POS_TOL_IN and err[1] < POS_TOL_IN and err[2] < RANGE_TOL_IN, \
            f"tick {r.tick} cam {r.side}: error {err} in (camera x, y, range)"
    # The outcome table has the batch runs' columns (plus the sensor), so tables concatenate.
    noise = runner.run_batch(EpisodeConfig(), np.array([INSTALL - 1]), np.array([0]), seed=0)
    assert set(noise.columns) | {"sensor"} == set(df.columns)


def test_fixed_light_bleeds_at_pose_e_and_operator_steps_in(fixed_run):
    """Fixed light that suits 12 in: at 5.75 in the left camera's dots bleed together and
    identification fails (paper §7); the target is placed by the operator's overlay."""
    df, records = fixed_run
    near = [r for r in records[0] if r.side == "l" and r.range_in < 6.0]
    assert near and all(r.result.status == "bled" for r in near)
    far = [r for r in records[0] if r.range_in >= 11.9]
    assert far and all(r.result.ok for r in far)
    assert df.iloc[0].interventions_manual_id >= 1


def test_replay_command_writes_frames_gif_and_row(tmp_path, capsys):
    from asal_batch.cli import main

    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "r"\nepisodes = 2\ninstalls = "5"\n', encoding="utf-8")
    out = tmp_path / "replay"
    assert main(["replay", str(study), "--episode", "0", "--out", str(out)]) == 0
    pngs = sorted(out.glob("attempt1_tick_*.png"))
    assert len(pngs) >= 4 and (out / "episode.gif").stat().st_size > 0
    import pandas as pd

    row = pd.read_csv(out / "episode.csv")
    assert len(row) == 1 and row.install.iloc[0] == INSTALL and row.sensor.iloc[0] == "vision"
    assert "installed" in capsys.readouterr().out


def test_replay_rejects_an_episode_out_of_range(tmp_path, capsys):
    from asal_batch.cli import main

    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "r"\nepisodes = 2\ninstalls = "5"\n', encoding="utf-8")
    assert main(["replay", str(study), "--episode", "2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asal-batch: error:") and "0..1" in err
