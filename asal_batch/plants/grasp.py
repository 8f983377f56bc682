"""The grasp-phase MJX plant (batched, jitted) and the helpers both plants share.

Both plants, this one and the C engine's (:mod:`asal_batch.plants.native`, the
parity reference), step the model of :mod:`asal_batch.plants.batch_model` and
drive the same controller functions of :mod:`asal_batch.guidance.procedure`;
they differ only in who integrates the physics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asal_batch.guidance import procedure as P
from asal_batch.plants import batch_model as bm
from asal_batch.plants import capture_table as T

#: Capture margin given to a close the C engine's physics missed but the table puts
#: inside the zone (a boundary case): just below zero, so the limit state says "failed".
MIN_MISS_MARGIN = 1e-6


def mat_to_quat(r):
    """Unit quaternion (w, x, y, z) of a rotation matrix (JAX, branch-free)."""
    t = jnp.trace(r)
    qs = jnp.stack([
        jnp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.array([r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]),
        jnp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]),
    ])
    diag = jnp.array([t, r[0, 0], r[1, 1], r[2, 2]])
    q = qs[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return q * jnp.sign(q[0] + 1e-12)


def interp_pose(p0, r0, p1, r1, a):
    """Pose a fraction ``a`` of the way from (p0, r0) to (p1, r1) (geodesic rotation)."""
    rel = r0.T @ r1
    angle = jnp.arccos(jnp.clip((jnp.trace(rel) - 1) / 2, -1.0, 1.0))
    axis = jnp.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    w = axis / (2 * jnp.sin(angle) + 1e-12) * angle
    return p0 + a * (p1 - p0), r0 @ P.rotvec(a * w)


#: Physics substeps of a move spent moving; the rest settle (and the force-torque
#: reading is averaged over them, as a filtered F/T sensor reports a static load).
N_MOVE = bm.SUBSTEPS // 3


def wrist_targets(p0, r0, p1, r1):
    """Wrist pose for each physics substep of one robot move (moves, then holds)."""
    n_move = N_MOVE
    alphas = jnp.minimum(jnp.arange(1, bm.SUBSTEPS + 1) / n_move, 1.0)
    ps, rs = jax.vmap(lambda a: interp_pose(p0, r0, p1, r1, a))(alphas)
    qs = jax.vmap(mat_to_quat)(rs)
    return ps, qs


def sense_from(xmat_ee, site_xpos, xmat_rec, sensordata, row, params, p_true, r_true):
    """What the plant reports after a move (the controller reads only ``torque``)."""
    rel = jnp.stack([xmat_ee.T @ (site_xpos[3] - site_xpos[1]), xmat_ee.T @ (site_xpos[4] - site_xpos[2])])
    # Joint mating (paper §4): the closed fingers clamp each vee groove, so what is
    # left to the 2 deg tolerance is the rotation about the strut axis (pitch), which
    # vision cannot correct. It is the end-effector's true pitch against the
    # receptacle's own clocking error; gravity sag does not change it (paper §4:
    # "because of the symmetry of the struts and nodes, pitch is not affected by the
    # gravity deflections"), so the pivot's sag rotation is not counted.
    ee_pitch = jnp.arctan2(xmat_ee[2, 0], xmat_ee[2, 2])
    clocking = jnp.abs(ee_pitch - params.axis_tilt[:, 0])
    return {"rel": rel, "torque": sensordata[3:6], "clocking": clocking,
            "clearance": P.clearance(p_true, r_true, row.obstacles, row.obstacle_ok)}


def close_with_table(cfg, params, plan, row, gs, sense, key):
    """The MJX plant's close: the contact physics' capture zone, tabulated per geometry.

    ``cfg.capture_radius`` is the boundary of the zone the C engine's contact
    model captures (:mod:`asal_batch.plants.capture_table`); a close seats the
    receptacle when its offset lies inside. Adds ``seated`` and ``capture_margin``
    to ``sense``.
    """
    req = P.close_request(cfg, params, plan, row, gs, sense, key)
    margin = T.capture_margin(cfg.capture_radius, req.rel_eff)
    return dict(sense, seated=margin >= 0, capture_margin=margin)


def _slot_controller(cfg, params, row, plan, gs, key):
    """Commanded and true pose of the next move."""
    p_cmd, r_cmd = P.grasp_command(cfg, plan, gs, row)
    p_true, r_true = P.robot_true_pose(params, p_cmd, r_cmd, key, cfg.robot_move_sigma)
    return p_cmd, r_cmd, p_true, r_true


def _import_mjx():
    """``mujoco.mjx``, imported with its "Failed to import warp" notice kept off stdout
    (stdout carries the command line's tables)."""
    import contextlib
    import sys

    with contextlib.redirect_stdout(sys.stderr):
        from mujoco import mjx
    return mjx


def run_grasp_mjx(cfg, table, params, ap, fields, return_trace: bool = False):
    """Batched grasp sequences in MJX (call under jit).

    Args:
        cfg: Static configuration.
        table: Install table (JAX arrays).
        params: Batched episode parameters.
        ap: Batched approach states.
        fields: Per-episode model fields (``batch_model.episode_fields``), JAX arrays.

    Returns:
        Batched final :class:`~asal_batch.guidance.grasp.GraspState`; with
        ``return_trace`` also the per-slot plant reports (for parity debugging).
    """
    mjx = _import_mjx()
    mx = mjx.put_model(bm._template())
    batched = {k: fields[k] for k in bm.MODEL_FIELDS}
    in_axes = jax.tree.map(lambda _: None, mx).replace(**{k: 0 for k in bm.MODEL_FIELDS})
    mxb = mx.replace(**batched)

    def one(m, p, a, qpos0):
        row = jax.tree.map(lambda x: x[p.install], table)
        plan = P.grasp_plan(cfg, row, a)
        gs = P.grasp_init(a)
        d = mjx.make_data(m).replace(qpos=qpos0)
        # Start at pose E as the approach left it (true pose).
        r_e = a.r_base @ P.pitch_up(P.aim(a.range_m))
        p0, r0 = P.robot_true_pose(p, a.p_cmd, r_e, jax.random.fold_in(p.key, 21), 0.0)
        keys = jax.random.split(jax.random.fold_in(p.key, 23), P.GRASP_SLOTS)

        def slot(carry, key):
            d, gs, p_prev, r_prev, active = carry
            _, _, p_true, r_true = _slot_controller(cfg, p, row, plan, gs, key)
            ps, qs = wrist_targets(p_prev, r_prev, p_true, r_true)
            d = d.replace(eq_active=active)

            def sub(d, pq):
                pw, qw = pq
                d = d.replace(qpos=d.qpos.at[0:3].set(pw).at[3:7].set(qw), qvel=d.qvel.at[0:6].set(0.0))
                d = mjx.step(m, d)
                return d, d.sensordata

            d, sensed = jax.lax.scan(sub, d, (ps, qs))
            sense = sense_from(d.xmat[2], d.site_xpos, d.xmat[3:5], sensed[N_MOVE:].mean(axis=0),
                               row, p, p_true, r_true)
            sense["move_time"] = jnp.linalg.norm(p_true - p_prev) / cfg.speed
            sense = close_with_table(cfg, p, plan, row, gs, sense, key)
            gs2, capture = P.grasp_after_move(cfg, p, plan, row, gs, sense, key)
            gs2 = jax.tree.map(lambda new, old: jnp.where(gs.done, old, new), gs2, gs)
            active = active | (capture & ~gs.done)
            return (d, gs2, p_true, r_true, active), {"rel": sense["rel"], "torque": sense["torque"],
                                                       "roll_offset": gs2.roll_offset}

        carry = (d, gs, p0, r0, jnp.zeros(2, bool))
        (d, gs, _, _, _), trace = jax.lax.scan(slot, carry, keys)
        return (gs, trace) if return_trace else gs

    return jax.vmap(one, in_axes=(in_axes, 0, 0, 0))(mxb, params, ap, fields["qpos0"])
