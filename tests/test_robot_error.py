"""The arm's absolute error that does not cancel (paper §1.1 "robot inaccuracies", §4, §5.2).

Relative vision guidance measures the targets from wherever the robot really is, so a
rigid error of the robot's frame cancels; the blind grasp moves from pose E do not
cancel what the error changes along them. The error field of
:func:`asal_batch.guidance.frames.robot_field` makes a blind move of length d err by
about ``sigma * d / L`` per axis (d << L), and by nothing when the field is off.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.episode import EpisodeConfig
from asal_batch.guidance.frames import robot_field, robot_true_pose

IN = C.INCH
#: The truss_runs batch shape (every install twice), so the sample compile is shared.
INSTALLS = np.repeat(np.arange(102), 2).astype(np.int32)
EPISODES = np.arange(204, dtype=np.int32)
#: Start points and directions of blind moves per episode.
N_MOVES = 64


def _blind_move_errors(params, d, seed=1):
    """Error the field adds to blind moves of length ``d`` [m] (n_episodes * N_MOVES, 3)."""
    k0, k1 = jax.random.split(jax.random.PRNGKey(seed))
    n = params.robot_field_phase.shape[0]
    # Start points within the reach of an install (about +/-12 in), random directions.
    p0 = 12 * IN * jax.random.uniform(k0, (n, N_MOVES, 3), minval=-1.0, maxval=1.0)
    u = jax.random.normal(k1, (n, N_MOVES, 3))
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)

    def one(p, a, b):
        return robot_field(p, b + d * a) - robot_field(p, b)

    err = jax.vmap(one)(params, u, p0)
    return np.asarray(err).reshape(-1, 3)


@pytest.fixture(scope="module")
def field_params(runner):
    """Episode draws at the defaults but a field easy to measure (1 in, 20 in)."""
    cfg = EpisodeConfig(robot_field_sigma=1.0 * IN, robot_field_length=20.0 * IN)
    return cfg, runner.sample(cfg, INSTALLS, EPISODES, seed=0)


def test_field_amplitude_is_robot_field_sigma(field_params):
    """Seed 0, 204 episodes x 64 points: the field's per-axis spread is its sigma (+/-10 %)."""
    cfg, params = field_params
    p = 12 * IN * jax.random.uniform(jax.random.PRNGKey(3), (204, N_MOVES, 3), minval=-1.0, maxval=1.0)
    e = np.asarray(jax.vmap(robot_field)(params, p)).reshape(-1, 3)
    assert np.allclose(e.std(axis=0) / cfg.robot_field_sigma, 1.0, atol=0.1)


def test_blind_move_error_grows_with_length(field_params):
    """Seed 0/1: the rms per-axis error of a blind move follows the Gaussian covariance,
    sigma * sqrt(2 (1 - exp(-d^2 / 2 L^2))) ~ sigma d / L, within 15 %, and grows with d."""
    cfg, params = field_params
    sig, L = cfg.robot_field_sigma, cfg.robot_field_length
    rms = []
    for d_in in (1.0, C.POSE_E_RANGE_IN, 12.0):
        d = d_in * IN
        err = _blind_move_errors(params, d)
        got = np.sqrt(np.mean(err ** 2))
        want = sig * np.sqrt(2 * (1 - np.exp(-d ** 2 / (2 * L ** 2))))
        assert got == pytest.approx(want, rel=0.15), d_in
        rms.append(got)
    assert rms[0] < rms[1] < rms[2]
    # The small-move limit: about sigma * d / L.
    assert rms[0] == pytest.approx(sig * 1.0 / C.ROBOT_FIELD_LENGTH_IN, rel=0.15)


def test_blind_move_error_vanishes_without_field(runner):
    """Field off and no rigid rotation: the rigid offset cancels exactly in a blind move
    (what relative guidance removes); with the field on, the same move errs."""
    off = EpisodeConfig(robot_field_sigma=0.0, robot_bias_rot_sigma_deg=0.0)
    on = off.replace(robot_field_sigma=C.ROBOT_FIELD_SIGMA_IN * IN)
    p_e = jnp.array([-C.POSE_E_RANGE_IN * IN, 0.0, -C.APPROACH_DEPTH_IN * IN])  # pose E, nominal
    goal = jnp.zeros(3)
    key = jax.random.PRNGKey(0)
    errs = {}
    for name, cfg in (("off", off), ("on", on)):
        params = runner.sample(cfg, INSTALLS, EPISODES, seed=0)

        def blind(p):
            a, _ = robot_true_pose(p, p_e, jnp.eye(3), key, 0.0)
            b, _ = robot_true_pose(p, goal, jnp.eye(3), key, 0.0)
            return (b - goal) - (a - p_e)

        errs[name] = np.asarray(jax.vmap(blind)(params))
    assert np.max(np.abs(errs["off"])) < 1e-7  # float32 rounding of metres
    # 6.9 in from pose E to the goal: about 0.1 * 6.9 / 20 = 0.035 in per axis.
    rms = np.sqrt(np.mean(errs["on"] ** 2)) / IN
    assert 0.02 < rms < 0.05


def test_robot_field_keys_are_validated():
    """A correlation length must be positive; the amplitude non-negative."""
    with pytest.raises(ValueError, match="robot_field_length"):
        EpisodeConfig(robot_field_length=0.0)
    with pytest.raises(ValueError, match="robot_field_sigma"):
        EpisodeConfig(robot_field_sigma=-1.0)


def test_field_draws_leave_existing_draws_alone(runner):
    """The field has its own keys: switching it changes no other episode draw."""
    a = runner.sample(EpisodeConfig(robot_field_sigma=0.0), INSTALLS, EPISODES, seed=0)
    b = runner.sample(EpisodeConfig(), INSTALLS, EPISODES, seed=0)
    for name in ("groove_offset", "robot_bias", "vap_error", "cam_mount", "operator_u", "fab_bias"):
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name
    assert not np.any(np.asarray(a.robot_field_amp))


def test_field_reaches_the_grasp(truss_runs):
    """End to end (seed 0, every install twice): a strong field (1 in, 10 in: a blind
    5.75 in move errs ~0.6 in per axis) spreads the capture errors and fails installs the
    default arm captures."""
    base = truss_runs()
    strong = truss_runs(robot_field_sigma=1.0 * IN, robot_field_length=10.0 * IN)
    cols = [c for c in base.columns if c.startswith("capture_err_y")]
    spread = np.nanstd(strong[cols].to_numpy()) / np.nanstd(base[cols].to_numpy())
    assert spread > 2.0
    assert strong.success.mean() < base.success.mean() - 0.1
