"""Shared test setup: headless rendering, single-threaded BLAS, a JAX compile cache.

Set before anything imports numpy, MuJoCo or JAX:
* ``MUJOCO_GL=egl``: offscreen rendering without a display.
* ``OPENBLAS_NUM_THREADS=1``: the frame model solves many tiny systems; BLAS threads
  fighting over two cores made one plan resolution 4x slower under load.
* a persistent JAX compilation cache under the pytest temp root, so that compiled
  batch functions are shared across test modules and reruns.
"""

import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
_cache = os.path.join(tempfile.gettempdir(), "asal_batch_jax_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def plan():
    """The default assembly plan at 1 g, resolved once for the whole session."""
    from asal_batch.truss.script import load_plan

    return load_plan()


@pytest.fixture(scope="session")
def runner(plan):
    """One :class:`asal_batch.runner.Runner` for the session: its compiled batch
    functions (one per batch shape and plant) are shared by every test module."""
    from asal_batch.runner import Runner

    return Runner(plan)


@pytest.fixture(scope="session")
def install5_shooter(plan):
    """One 12 mm :class:`asal_batch.vision.validation.shooter.InstallShooter` of install 5 for the session
    (one scene compile and one GL context; tests set the pose, lights and fabrication
    they need)."""
    from asal_batch.vision.validation.shooter import InstallShooter

    shooter = InstallShooter(plan, 5, "12mm")
    yield shooter
    shooter.close()


@pytest.fixture(scope="session")
def truss_runs(plan, runner):
    """``go(**config_changes)``: every install of the truss twice (204 episodes, seed 0,
    one batch shape so one compile), cached per configuration for the whole session
    (the paper-claim and tolerance-sensitivity tests share the baseline run)."""
    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import run_episodes

    cache = {}

    def go(**changes):
        key = tuple(sorted(changes.items()))
        if key not in cache:
            cache[key] = run_episodes(plan, EpisodeConfig(**changes), range(1, 103), 2, seed=0,
                                      batch_size=204, runner=runner)
        return cache[key]

    return go
