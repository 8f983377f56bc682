"""The target search (paper §7) and collision stops in the approach.

The search: every commanded search pose is the search base rotated by that step's
roll and yaw about the located end, in the paper's order (roll in 1 deg steps to
+/-3 deg, then yaw 1 deg outward and roll again, until 3 deg of yaw), never
composed with the previous step. A fake sensor that never finds the second target
drives one episode's controller (:func:`~asal_batch.guidance.procedure.tick_decide`,
unjitted) through the whole search to its end.

Collisions: the end-effector touching a pre-installed strut during the approach
stops the robot; ``collision_recovery`` says whether the episode fails at once or
the operator aborts to the VAP and re-initiates (paper §6), an intervention.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch.episode import EpisodeConfig
from asal_batch.guidance import procedure as P
from asal_batch.guidance.search import search_angles, search_step

#: Install row with two targets (install 1, direct), and the batch shape of tests/test_episodes.py.
ROW = 0
BATCH = 16


def paper_schedule(roll_limit: int, yaw_limit: int):
    """The (roll, yaw) [deg] of each search step, written out from paper §7's text."""
    rolls = list(range(1, roll_limit + 1)) + [-r for r in range(1, roll_limit + 1)]
    steps = [(r, 0) for r in rolls]
    for yaw in range(1, yaw_limit + 1):
        steps += [(0, yaw)] + [(r, yaw) for r in rolls]
    return steps


@pytest.mark.parametrize("limits", [(3, 3), (2, 2), (1, 1), (3, 0)])
def test_search_step_schedule_is_the_papers_order(limits):
    knobs = EpisodeConfig(search_roll_limit_deg=limits[0], search_yaw_limit_deg=limits[1]).knobs()
    n = int(search_step(knobs, jnp.zeros((), jnp.int32))[2])
    want = paper_schedule(*limits)
    assert n == len(want)
    got = [np.degrees(np.array(search_step(knobs, jnp.asarray(k))[:2])) for k in range(n)]
    np.testing.assert_allclose(got, want, atol=1e-4)


def _fake_sensor(knobs, consts, params, row, st, key):
    """One image pair in which the left target (side 0) is identified exactly and the
    right one (side 1) is never in view."""
    pose = P.tick_pose(knobs, params, row, st, key)
    sels, owns = P.noise_sense(knobs, consts, params, row, pose)
    owns = owns._replace(in_view=jnp.array([True, False]), detected=jnp.array([True, False]))
    obs = sels.obs._replace(position=owns.true_position, detected=jnp.array([True, False]))
    sels = sels._replace(found=jnp.array([True, False]), index=jnp.array([0, -1], jnp.int32),
                         n_found=jnp.array([1, 0], jnp.int32), obs=obs)
    return pose, sels, owns


def _episode(runner, cfg):
    """(knobs, consts, params, row) of one episode of install row ROW."""
    params = runner.sample(cfg, np.full(BATCH, ROW, np.int32), np.arange(BATCH, dtype=np.int32), seed=0)
    params = jax.tree.map(lambda x: x[0], params)
    row = jax.tree.map(lambda x: x[ROW], runner.table)
    knobs = cfg.knobs()
    return knobs, P.approach_consts(knobs, runner.noise_params, row), params, row


@pytest.fixture(scope="module")
def searched(runner):
    """The commanded poses of an approach whose second target is never found."""
    knobs, consts, params, row = _episode(runner, EpisodeConfig())
    assert bool(row.has_rec.all())
    st = P.approach_init(knobs, row)
    states = [st]
    with jax.disable_jit():
        for key in P.approach_keys(params):
            if not bool(P.approach_active(st)):
                break
            pose, sels, owns = _fake_sensor(knobs, consts, params, row, st, key)
            st = P.tick_decide(knobs, consts, params, row, st, pose, sels, owns)
            states.append(st)
    return states


def test_search_poses_are_the_base_rotated_about_the_located_end(searched):
    """Every commanded search pose, in order, against the schedule: the search base
    rolled and yawed outward about the located (left) end, never compounded."""
    search = [s for s in searched if int(s.mode) == 1]
    base = search[0]
    r0, p0 = np.asarray(base.r_base), np.asarray(base.p_cmd)
    np.testing.assert_allclose(np.asarray(base.search_r0), r0, atol=1e-7)
    end0 = p0 + r0[:, 1] * P.H  # the left end's finger centre, over the located target
    want = paper_schedule(3, 3)
    poses = search[1:]  # the poses after the base, one per search step
    assert len(poses) == len(want)
    yaw_sign = -1.0  # searching for the right end (-Y): outward is a negative yaw about Z
    for (roll, yaw), s in zip(want, poses):
        r = np.asarray(s.r_base)
        expect = r0 @ np.asarray(P.rot_z(np.radians(yaw_sign * yaw))) @ np.asarray(P.rot_x(np.radians(roll)))
        np.testing.assert_allclose(r, expect, atol=1e-5)
        np.testing.assert_allclose(np.asarray(s.p_cmd) + r[:, 1] * P.H, end0, atol=1e-6)
        got_roll, got_yaw = np.degrees(np.array(search_angles(jnp.asarray(r0), jnp.asarray(r))))
        assert abs(got_roll - roll) < 1e-3 and abs(abs(got_yaw) - yaw) < 1e-3


def test_search_to_its_end_fails_and_reports_its_extent(searched):
    end = searched[-1]
    assert int(end.mode) == 3 and int(end.failure) == int(P.Failure.TARGET_NOT_FOUND)
    assert int(end.search_steps) == len(paper_schedule(3, 3))
    assert bool(end.needed_search) and not bool(end.search_found)
    # The outcome columns search_roll_max_deg / search_yaw_max_deg: read back from the commanded poses.
    assert np.degrees(float(end.search_roll_max)) == pytest.approx(3.0, abs=1e-3)
    assert np.degrees(float(end.search_yaw_max)) == pytest.approx(3.0, abs=1e-3)


def _blocked_row(row, pose):
    """The install row with a pre-installed strut laid across the end-effector's beam
    at the tool's true pose (a strut the approach runs into)."""
    c = pose.p_true + pose.r_true @ jnp.asarray(P.EE_PROXIES[0].mean(axis=0))
    ends = jnp.stack([c - 0.1 * pose.r_true[:, 2], c + 0.1 * pose.r_true[:, 2]])
    return row._replace(obstacles=row.obstacles.at[0].set(ends), obstacle_ok=row.obstacle_ok.at[0].set(True))


@pytest.mark.parametrize("recovery", ["abort", "operator"])
def test_collision_stops_the_approach(runner, recovery):
    """Contact at the VAP: the approach ends there as collision_approach, nothing moves;
    the operator's recovery is counted (it aborts to the VAP, paper §6)."""
    cfg = EpisodeConfig(collision_recovery=recovery)
    knobs, consts, params, row = _episode(runner, cfg)
    st = P.approach_init(knobs, row)
    key = P.approach_keys(params)[0]
    with jax.disable_jit():
        pose = P.tick_pose(knobs, params, row, st, key)
        sels, owns = P.noise_sense(knobs, consts, params, row, pose)
        clear = P.tick_decide(knobs, consts, params, row, st, pose, sels, owns)
        blocked = _blocked_row(row, pose)
        assert bool(P.collides(pose.p_true, pose.r_true, blocked.obstacles, blocked.obstacle_ok))
        hit = P.tick_decide(knobs, consts, params, blocked, st, pose, sels, owns)
    assert int(clear.failure) == 0 and int(clear.n_collision_stop) == 0
    assert int(hit.mode) == 3 and int(hit.failure) == int(P.Failure.COLLISION_APPROACH)
    assert bool(hit.collided) and int(hit.n_collision_stop) == 1
    assert int(hit.approach_steps) == 0 and int(hit.search_steps) == 0
    np.testing.assert_allclose(np.asarray(hit.p_cmd), np.asarray(st.p_cmd))
    assert int(hit.n_collision_abort) == (1 if recovery == "operator" else 0)


@pytest.mark.parametrize("text, expected", [
    ('collision_recovery = "ignore"', ["[config] collision_recovery = 'ignore' is not allowed", "'operator'",
                                       "'abort'"]),
    ("collision_recovery = 1", ["[config] collision_recovery = 1", "string"]),
    ('collision_recovry = "abort"', ["collision_recovry", "collision_recovery"]),
])
def test_collision_recovery_key_is_validated_in_study_files(tmp_path, text, expected):
    from asal_batch.study import StudyError, load_study

    path = tmp_path / "trial.toml"
    path.write_text(f"[config]\n{text}\n")
    with pytest.raises(StudyError) as info:
        load_study(path)
    for part in expected:
        assert part in str(info.value), (part, str(info.value))


@pytest.fixture(scope="module")
def blocked_runner(runner):
    """A copy of the session runner whose every install has a strut across the
    end-effector's beam at the nominal VAP: every attempt collides on arrival."""
    import copy

    tab = runner.table_np
    vap = tab.vap  # (n, 4, 4) nominal VAP tool poses
    centre = vap[:, :3, 3] + np.einsum("nij,j->ni", vap[:, :3, :3], P.EE_PROXIES[0].mean(axis=0))
    z = vap[:, :3, 2]
    obstacles = tab.obstacles.copy()
    ok = tab.obstacle_ok.copy()
    obstacles[:, 0] = np.stack([centre - 0.1 * z, centre + 0.1 * z], axis=1)
    ok[:, 0] = True
    blocked = copy.copy(runner)
    blocked.table_np = tab._replace(obstacles=obstacles, obstacle_ok=ok)
    blocked.table = jax.tree.map(jnp.asarray, blocked.table_np)
    return blocked


def test_collision_recovery_abort_fails_and_operator_retries(blocked_runner):
    """``abort``: the episode fails at once. ``operator``: each collision stop is an
    operator abort (an intervention) followed by a re-initiation from the VAP, so with
    a strut that is always in the way the episode fails after max_attempts, with
    max_attempts interventions and the return to the VAP in its robot time."""
    rows = np.array([3, 0, 7, 4, 5, 9, 25, 60, 101, 2, 6, 13, 30, 45, 70, 90], np.int32)  # tests/test_episodes.py
    eps = np.arange(BATCH, dtype=np.int32)
    out = {rec: blocked_runner.run_batch(EpisodeConfig(collision_recovery=rec), rows, eps, seed=0)
           for rec in ("abort", "operator")}
    a, o = out["abort"], out["operator"]
    assert (a.failure == "collision_approach").all() and (o.failure == "collision_approach").all()
    assert (a.attempts == 1).all() and (a.interventions_abort == 0).all() and (a.collision_stops == 1).all()
    assert (o.attempts == 2).all() and (o.interventions_abort == 2).all() and (o.collision_stops == 2).all()
    cfg = EpisodeConfig()
    assert (o.robot_time_s >= a.robot_time_s + cfg.vap_return_time + 2 * cfg.operator_time - 1e-6).all()
