"""A batch split across devices gives the one-device results; the package asks XLA for the host devices.

The device count is fixed per process, so one side of the comparison runs in a
subprocess (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) while this
process runs the other on the session's runner, on the batch of
tests/test_episodes.py (16 episodes of every scenario, seed 0: the same compiled
shape). Both processes share the persistent compile cache of conftest.py, so
only the first run of the suite compiles the subprocess's shape.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asal_batch import HOST_DEVICE_FLAG, HOST_DEVICES_ENV, host_device_count
from asal_batch.episode import EpisodeConfig
from asal_batch.runner import RETRY_BATCH, device_batch, device_count, retry_shape

#: The batch of tests/test_episodes.py (installs of all four scenarios).
ROWS = np.array([3, 0, 7, 4, 5, 9, 25, 60, 101, 2, 6, 13, 30, 45, 70, 90], np.int32)
EPISODES = np.arange(len(ROWS), dtype=np.int32)
#: Tolerance of the continuous columns: the per-device batch is smaller, and XLA
#: may round a float32 reduction of another batch shape differently (one value in
#: the 16 x 97 table moved by 4.8e-7 N m in the run that set this); outcome
#: columns must be identical.
FLOAT_RTOL, FLOAT_ATOL = 1e-5, 1e-6
REPO = Path(__file__).resolve().parents[1]

_CHILD = textwrap.dedent("""
    import sys
    import asal_batch  # before jax: sets up the devices
    import numpy as np
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import Runner, device_count
    from asal_batch.truss.script import load_plan

    rows = np.array({rows}, np.int32)
    runner = Runner(load_plan())
    frames = {{"full": runner.run_batch(EpisodeConfig(), rows, np.arange(len(rows), dtype=np.int32), 0, 0)}}
    if device_count() > 1:  # an odd batch, padded to the device count: the same compiled shape
        frames["odd"] = runner.run_batch(EpisodeConfig(), rows[:-1], np.arange(len(rows) - 1, dtype=np.int32), 0, 0)
    for name, df in frames.items():
        df.to_pickle(sys.argv[1] + "." + name)
    print(device_count())
""")


def _child_env(devices: int | None) -> dict:
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.pop("JAX_NUM_CPU_DEVICES", None)
    env.pop(HOST_DEVICES_ENV, None)
    if devices is not None:
        env["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={devices}"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return env


def _assert_same_outcomes(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=FLOAT_RTOL, atol=FLOAT_ATOL, equal_nan=True, err_msg=c)
        else:
            assert (x == y).all(), c


def test_batch_split_over_two_devices_gives_the_one_device_table(runner, tmp_path):
    """Seed 0, 16 episodes: 1 and 2 devices give the same outcome rows, and a 15-episode
    batch (padded to 16 on 2 devices) gives the first 15 of them."""
    here = device_count()
    other = 1 if here > 1 else 2
    out = tmp_path / "child"
    child = subprocess.Popen([sys.executable, "-c", _CHILD.format(rows=ROWS.tolist()), str(out)],
                             env=_child_env(other), cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    # This process's side runs while the child runs (two cores, two compiles at once).
    try:
        mine = {"full": runner.run_batch(EpisodeConfig(), ROWS, EPISODES, seed=0, point=0)}
        if here > 1:
            mine["odd"] = runner.run_batch(EpisodeConfig(), ROWS[:-1], EPISODES[:-1], seed=0, point=0)
    finally:
        stdout, stderr = child.communicate(timeout=900)
    assert child.returncode == 0, stderr[-3000:]
    assert int(stdout.split()[-1]) == other
    theirs = {name: pd.read_pickle(f"{out}.{name}") for name in ("full", "odd") if Path(f"{out}.{name}").exists()}
    one, many = (mine, theirs) if here == 1 else (theirs, mine)
    _assert_same_outcomes(one["full"], many["full"])
    assert len(many["odd"]) == len(ROWS) - 1
    _assert_same_outcomes(one["full"].iloc[:-1].reset_index(drop=True), many["odd"])


def _devices_seen(env: dict) -> tuple[int, str]:
    code = "import asal_batch, os, jax; print(jax.device_count(), os.environ.get('XLA_FLAGS', ''))"
    got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    n, _, flags = got.stdout.strip().partition(" ")
    return int(n), flags


def test_host_devices_are_opt_in_and_the_users_xla_flags_win():
    """One CPU device by default (two crashed JAX's cache writes with jaxlib 0.9.2);
    ASAL_BATCH_HOST_DEVICES=all gives one per core, a number that many; a user's
    XLA_FLAGS is kept; a bad value is named."""
    env = _child_env(None)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop(HOST_DEVICES_ENV, None)
    assert _devices_seen(env) == (1, "")
    env[HOST_DEVICES_ENV] = "all"
    assert _devices_seen(env) == (host_device_count(), f"{HOST_DEVICE_FLAG}={host_device_count()}")
    env[HOST_DEVICES_ENV] = "2"
    assert _devices_seen(env) == (2, f"{HOST_DEVICE_FLAG}=2")
    env["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}=3"
    assert _devices_seen(env) == (3, f"{HOST_DEVICE_FLAG}=3")
    env.pop("XLA_FLAGS")
    env[HOST_DEVICES_ENV] = "many"
    bad = subprocess.run([sys.executable, "-c", "import asal_batch"], env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and HOST_DEVICES_ENV in bad.stderr


@pytest.mark.parametrize("n, batch, want", [
    (1, 1024, RETRY_BATCH), (RETRY_BATCH, 1024, RETRY_BATCH), (RETRY_BATCH + 1, 1024, 2 * RETRY_BATCH),
    (200, 1024, 256), (600, 1024, 1024), (3, 16, 16), (16, 16, 16),
])
def test_retry_shape_doubles_from_the_base_and_stops_at_the_batch(n, batch, want):
    assert retry_shape(n, batch) == want


def test_device_batch_is_the_next_multiple_of_the_device_count():
    d = device_count()
    assert [device_batch(n) for n in (1, d, d + 1)] == [d, d, 2 * d]
