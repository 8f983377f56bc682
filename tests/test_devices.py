"""A batch split across devices gives the outcomes of one device.

On a CPU the package starts one XLA host device per usable core
(``asal_batch/__init__.py``) and the runner splits each batch along its
episodes (``Runner.shard``). This needs at least two devices (CI has two cores).
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch.episode import EpisodeConfig
from asal_batch.runner import Runner

#: Episodes of the comparison: installs 1-16 cover all four scenarios.
INSTALL_ROWS = np.arange(16, dtype=np.int32)
#: Outcomes are the same; float columns are not bit-identical. XLA compiles the
#: half-size shard with other vector code, so a float32 result may differ in its
#: last bit, and the grasp's physics carries that on: seen, in one episode of 16,
#: a capture error off by 2.3e-6 in and the peak wrist torque by 3.4e-4 N m
#: (1.7e-5 of it). Tolerance 1e-4 relative plus 1e-4 absolute, far below
#: anything a study reads.
FLOAT_RTOL = 1e-4
FLOAT_ATOL = 1e-4


@pytest.fixture(scope="module")
def split_and_single(plan, runner):
    if len(runner.devices) < 2:
        pytest.skip("one local device: nothing to split (set ASAL_BATCH_HOST_DEVICES or use 2+ cores)")
    cfg = EpisodeConfig()
    eps = np.arange(len(INSTALL_ROWS), dtype=np.int32)
    split = runner.run_batch(cfg, INSTALL_ROWS, eps, seed=0)
    single = Runner(plan, devices=1).run_batch(cfg, INSTALL_ROWS, eps, seed=0)
    odd = runner.run_batch(cfg, INSTALL_ROWS[:15], eps[:15], seed=0)
    return split, single, odd


def test_split_batch_has_the_outcomes_of_one_device(split_and_single):
    split, single, _ = split_and_single
    assert list(split.columns) == list(single.columns) and len(split) == len(single) == len(INSTALL_ROWS)
    for col in split.columns:
        a, b = split[col].to_numpy(), single[col].to_numpy()
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=FLOAT_RTOL, atol=FLOAT_ATOL, err_msg=col)
        else:
            assert (a == b).all(), col


def test_a_batch_not_a_multiple_of_the_devices_is_padded_and_cut(split_and_single):
    split, _, odd = split_and_single
    assert len(odd) == 15
    assert odd.equals(split.iloc[:15])
