"""The target search for a missing second target (paper §7).

"After positioning the appropriate end of the end-effector over the located
target, a roll search begins in 1° increments up to ±3°. If the target still is
not located, the end-effector is yawed 1° to expand the field of view outward,
and the roll search is repeated. The entire cycle is repeated until the robot has
yawed 3°." Every search pose is the *search base* (the pose where the search
began, its located end over the located target) rotated by that step's roll and
yaw about the located end: the steps are set points of one schedule, never
composed with the previous step's pose.
"""

from __future__ import annotations

import jax.numpy as jnp

from asal_batch.guidance.frames import H, SIDE_SIGN, rot_x, rot_z


def search_step(cfg, k):
    """(roll, yaw) [rad] of search step ``k`` from the search base, and the number of steps.

    The schedule (paper §7), with the defaults: roll +1, +2, +3, -1, -2, -3 deg at
    yaw 0 (the base itself was imaged when the search began); yaw outward to 1 deg
    (one image at roll 0, the yaw move itself), then the same roll steps; and so on
    up to the yaw limit. The image after the yaw move is a choice of reading: the
    incremental-step system processes images after every move (§5.1), and the
    yawed view is the field "expanded outward" before the roll search repeats.
    Computed from traced limits, so sweeping them does not recompile.
    """
    n_roll = jnp.maximum(jnp.floor(cfg.search_roll_limit_deg / cfg.search_roll_step_deg + 1e-6), 1.0)
    n_yaw = jnp.floor(cfg.search_yaw_limit_deg / cfg.search_yaw_step_deg + 1e-6)
    first = 2.0 * n_roll  # yaw 0: the roll steps only
    per_level = first + 1.0  # each yawed level: the yaw move, then the roll steps
    kf = k.astype(jnp.float32)
    later = kf >= first
    level = jnp.where(later, 1.0 + jnp.floor((kf - first) / per_level), 0.0)
    # Index within the level's roll steps; -1 is the yaw move (roll 0).
    idx = jnp.where(later, jnp.mod(kf - first, per_level) - 1.0, kf)
    sign = jnp.where(idx < n_roll, 1.0, -1.0)
    roll = jnp.where(idx < 0, 0.0, (jnp.mod(idx, n_roll) + 1.0) * cfg.search_roll_step_deg * sign)
    yaw = level * cfg.search_yaw_step_deg
    return jnp.radians(roll), jnp.radians(yaw), (first + n_yaw * per_level).astype(jnp.int32)


def search_status(st, active, searching, two, have, n_have, n_search):
    """Whether a search starts, which side it looks for, and whether it ended.

    Args:
        st: The :class:`~asal_batch.guidance.approach.ApproachState` before this tick.
        active: The approach still takes images.
        searching: A search is under way.
        two: The install expects two targets.
        have: (2,) a target estimate is available after this tick's images.
        n_have: Number of expected targets located.
        n_search: Number of search steps (:func:`search_step`).

    Returns:
        ``(start_search, missing, search_done, search_out)``: a search starts (one of
        two targets located), the side it looks for, the searched target was found,
        the search ran out of steps.
    """
    start_search = active & ~searching & two & (n_have == 1)
    missing = jnp.argmin(have.astype(jnp.int32))
    search_done = searching & have[st.search_side]
    search_out = searching & ~have[st.search_side] & (st.search_k >= n_search)
    return start_search, missing, search_done, search_out


def search_pose(cfg, search_side, search_k, p0, r0, n_search):
    """Commanded pose of search step ``search_k``: the search base ``(p0, r0)``
    rolled (about tool X) and yawed outward (about tool Z) about the located end,
    which stays over its target.

    Args:
        cfg: Configuration (the search steps and limits).
        search_side: Side searched for (the located end is the other one).
        search_k: Step index (:func:`search_step`).
        p0: Tool position of the search base (install frame).
        r0: Tool orientation of the search base, without the aiming pitch.
        n_search: Number of steps.

    Returns:
        ``(position, rotation)`` of the tool in the install frame.
    """
    k = jnp.minimum(search_k, n_search - 1)
    s_loc = 1 - search_side
    roll_k, yaw_k, _ = search_step(cfg, k)
    yaw_k = yaw_k * SIDE_SIGN[search_side]
    # The located end's finger centre: the pivot of every search rotation.
    end_loc = p0 + r0[:, 1] * SIDE_SIGN[s_loc] * H
    rs = r0 @ rot_z(yaw_k) @ rot_x(roll_k)
    p_search = end_loc - rs[:, 1] * SIDE_SIGN[s_loc] * H
    return p_search, rs


def search_angles(r0, r):
    """(roll, yaw) [rad] of orientation ``r`` from the search base ``r0``, read back
    from the matrices as ``r = r0 @ rot_z(yaw) @ rot_x(roll)`` (the outcome columns
    measure the commanded poses this way)."""
    rel = r0.T @ r
    yaw = jnp.arctan2(rel[1, 0], rel[0, 0])
    roll = jnp.arctan2(rel[2, 1], rel[2, 2])
    return roll, yaw
