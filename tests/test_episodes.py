"""Batched installation episodes: parity of the two plants, determinism, replay.

Small batches (16 episodes over installs of every scenario) keep compile and run
time low; the statistical acceptance checks of the paper baseline need larger
runs and live with the study runner.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch.episode import EpisodeConfig
from asal_batch.guidance.procedure import Failure

#: Install rows covering all four scenarios (installs 4 single, 1 direct, 8 greater, 5 less, ...).
ROWS = np.array([3, 0, 7, 4, 5, 9, 25, 60, 101, 2, 6, 13, 30, 45, 70, 90], np.int32)
EPISODES = np.arange(len(ROWS), dtype=np.int32)
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]


@pytest.fixture(scope="module")
def mjx_batch(runner):
    return runner.run_batch(EpisodeConfig(), ROWS, EPISODES, seed=0, point=0, backend="mjx")


def test_outcome_table_shape_and_values(mjx_batch):
    df = mjx_batch
    assert len(df) == len(ROWS)
    assert set(df.scenario) == {"single", "direct", "greater", "less"}
    assert set(df.failure) <= {f.name.lower() for f in Failure}
    assert (df.success == (df.failure == "none")).all()
    assert np.all(np.isfinite(df[["robot_time_s", "peak_wrist_torque_nm"]].values))
    assert (df.approach_steps >= 1).all()
    assert (df.robot_time_s > 0).all()


def test_mjx_and_native_plants_agree(runner, mjx_batch):
    """Same episodes, same sensor draws: same outcome, capture errors within 0.01 in."""
    native = runner.run_batch(EpisodeConfig(), ROWS, EPISODES, seed=0, point=0, backend="mujoco")
    assert (native.failure.values == mjx_batch.failure.values).mean() >= 0.99
    diff = np.abs(native[CAPTURE_COLS].values - mjx_batch[CAPTURE_COLS].values)
    assert np.nanmax(diff) <= 0.01


def test_same_seed_same_table_other_seed_differs(runner, mjx_batch):
    again = runner.run_batch(EpisodeConfig(), ROWS, EPISODES, seed=0, point=0, backend="mjx")
    assert again.equals(mjx_batch)
    other = runner.run_batch(EpisodeConfig(), ROWS, EPISODES, seed=1, point=0, backend="mjx")
    assert not np.allclose(other[CAPTURE_COLS].values, mjx_batch[CAPTURE_COLS].values, equal_nan=True)


def test_episode_replayed_alone_equals_its_row(runner, mjx_batch):
    k = 3
    alone = runner.run_batch(EpisodeConfig(), ROWS[k:k + 1], EPISODES[k:k + 1], seed=0, point=0, backend="mjx")
    row = mjx_batch.iloc[k]
    assert alone.failure[0] == row.failure
    assert np.allclose(alone[CAPTURE_COLS].values[0], row[CAPTURE_COLS].values.astype(float), equal_nan=True,
                       atol=1e-6)


@pytest.mark.parametrize("change, match", [
    ({"lighting": "dim"}, "lighting"),
    ({"lens": "8mm"}, "lens"),
    ({"vee_groove_width_in": 0.0}, "vee_groove_width_in"),
    ({"vee_groove_width_in": 0.15}, "wider than the 0.2 in finger blade"),
    ({"receptacle_diameter_in": 1.8}, "below finger_tip_clearance_in"),
    ({"finger_chamfer_in": 0.6}, "finger_chamfer_in"),
    ({"finger_friction": -0.1}, "finger_friction"),
    ({"operator_assist_success": 1.5}, "operator_assist_success"),
    ({"strut_length_sigma": -1.0}, "strut_length_sigma"),
    ({"max_attempts": 0}, "max_attempts"),
])
def test_bad_configuration_is_named(change, match):
    with pytest.raises(ValueError, match=match):
        EpisodeConfig(**change)
