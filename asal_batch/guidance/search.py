"""The target search for a missing second target (paper §7).

From the located end, the end-effector rolls in steps to the roll limit on either
side; if the second target is still not found it yaws one step outward and rolls
again, until the yaw limit.
"""

from __future__ import annotations

import jax.numpy as jnp

from asal_batch.guidance.frames import H, SIDE_SIGN, rot_x, rot_z


def search_step(cfg, k):
    """(roll, yaw) [rad] of search step ``k`` and the number of steps (paper §7):
    roll +1..+3, then -1..-3 deg at yaw 0; yaw outward one step and repeat, until
    the yaw limit. Computed from traced limits, so sweeping them does not recompile."""
    n_roll = jnp.maximum(jnp.floor(cfg.search_roll_limit_deg / cfg.search_roll_step_deg + 1e-6), 1.0)
    n_yaw = jnp.floor(cfg.search_yaw_limit_deg / cfg.search_yaw_step_deg + 1e-6) + 1.0
    per_level = 2.0 * n_roll
    kf = k.astype(jnp.float32)
    level = jnp.floor(kf / per_level)
    idx = kf - level * per_level
    sign = jnp.where(idx < n_roll, 1.0, -1.0)
    roll = (jnp.mod(idx, n_roll) + 1.0) * cfg.search_roll_step_deg * sign
    yaw = level * cfg.search_yaw_step_deg
    return jnp.radians(roll), jnp.radians(yaw), (n_yaw * per_level).astype(jnp.int32)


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


def search_pose(cfg, st, n_search):
    """Commanded pose of the current search step: roll (about X) and yaw outward
    (about Z) about the located end, which stays over its target.

    Returns:
        ``(position, rotation)`` of the tool in the install frame.
    """
    k = jnp.minimum(st.search_k, n_search - 1)
    s_loc = 1 - st.search_side
    roll_k, yaw_k, _ = search_step(cfg, k)
    yaw_k = yaw_k * SIDE_SIGN[st.search_side]
    end_loc = st.p_cmd + st.r_base[:, 1] * SIDE_SIGN[s_loc] * H
    rs = st.r_base @ rot_z(yaw_k) @ rot_x(roll_k)
    p_search = end_loc + rs @ (-SIDE_SIGN[s_loc] * H * jnp.array([0.0, 1.0, 0.0]))
    return p_search, rs
