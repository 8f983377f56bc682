"""The alignment calculations from the target estimates (paper §4).

One target located: a translation onto it. Two targets: the centre between them,
yaw from their range difference and roll from their height difference; pitch is
never corrected (two points fix a line, not a plane).
"""

from __future__ import annotations

import jax.numpy as jnp

from asal_batch.guidance.frames import H, SIDE_SIGN, rot_x, rot_z


def alignment(est, have, r_base):
    """Goal orientation and tool centre from the groove estimates.

    Args:
        est: (2, 3) groove estimates in the install frame.
        have: (2,) an estimate is available.
        r_base: Commanded orientation without the aiming pitch.

    Returns:
        ``(r_goal, centre, centre_one)``: the corrected orientation (yaw and roll
        when both targets are located), the tool centre the estimates give, and
        the centre from the one located target alone.
    """
    g = est
    d = g[0] - g[1]
    sep = jnp.linalg.norm(d) + 1e-9
    d_tool = r_base.T @ d
    yaw = jnp.arctan2(-d_tool[0], sep)
    roll = jnp.arctan2(d_tool[2], sep)
    both = have[0] & have[1]
    r_goal = jnp.where(both, r_base @ rot_z(yaw) @ rot_x(roll), r_base)
    s_one = jnp.argmax(have.astype(jnp.int32))
    centre_one = g[s_one] - SIDE_SIGN[s_one] * H * r_base[:, 1]
    centre = jnp.where(both, 0.5 * (g[0] + g[1]), centre_one)
    return r_goal, centre, centre_one
