"""The grasp sequences E -> goal (paper §5.2), one episode in pure JAX.

A fixed schedule of *slots*, one robot move each, built from the targets' stored
estimates (the targets are no longer visible); a plant steps the physics between
the controller's decisions. After each move the controller reads the cross-fire
bits and the wrist force-torque sensor: it closes fingers, relieves the roll load
the pull puts on the wrist, and the supervisor decides the outcome.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asal_batch import constants as C
from asal_batch.guidance import operator as O
from asal_batch.guidance import supervisor as S
from asal_batch.guidance.collision import FAR_CLEARANCE
from asal_batch.guidance.frames import H, IN, SIDE_SIGN, rot_x, rot_z

#: Grasp slots (robot moves) of the longest sequence.
GRASP_SLOTS = 9
#: Gain of the force-torque roll relief (paper §5.2 gives no number): the wrist rolls
#: about the free end by this fraction of the twist q = -tau / k the sensor reports.
#: 0.5 unloads a captured end held by a stiff pivot: rolling about the free end moves
#: the wrist centre by half of what it moves the captured end (and a softer pivot
#: would want a little more).
RELIEF_GAIN = 0.5
#: The greater sequence's halfway relief (§5.2: "relieve loads induced by the
#: translation") relieves the twist of the whole translation: the pull's second half
#: twists the end-effector as much again, so the measured twist is doubled. choice,
#: from a check on installs 8-76 (16 episodes each): relieving only the measured
#: twist left a 0.3 to 0.59 in Z bias at the fixed receptacle when its fingers
#: closed; the anticipating relief leaves 0.05 in; no relief misses Z (fig. 19).
RELIEF_AHEAD_FACTOR = 2.0

#: Slot actions.
NONE, CLOSE_L, CLOSE_R, CLOSE_BOTH, RELIEVE, RELIEVE_AHEAD = 0, 1, 2, 3, 4, 5


class _PlanFrame(NamedTuple):
    """What the sequences' poses are built from: the pitch-free orientation and its
    axes, pose E's range and depth, the stored groove estimates, the movable (m)
    and fixed (f) sides with their signs, and the tool centres that put a finger
    pair on a groove."""

    rg: jnp.ndarray
    x: jnp.ndarray
    y: jnp.ndarray
    z: jnp.ndarray
    e: float
    d: float
    g: jnp.ndarray
    m: jnp.ndarray
    f: jnp.ndarray
    sm: jnp.ndarray
    sf: jnp.ndarray
    mid: jnp.ndarray
    c_final: jnp.ndarray
    c_m: jnp.ndarray


def _stack(items):
    """Poses and actions of a sequence, padded to GRASP_SLOTS with its last slot."""
    items = items + [items[-1]] * (GRASP_SLOTS - len(items))
    ps = jnp.stack([p for (p, _), _ in items])
    rs = jnp.stack([r for (_, r), _ in items])
    acts = jnp.array([a for _, a in items])
    return ps, rs, acts


def _plan_direct(fr: _PlanFrame, row, scen):
    """Single receptacle, or separation equal to the end-effector length: remove the
    pitch, translate in Z into the insertion plane, translate in X to capture."""
    X, Y, Z, e, d, g = fr.x, fr.y, fr.z, fr.e, fr.d, fr.g
    s_one = jnp.where(row.has_rec[0], 0, 1)
    c_single = g[s_one] - SIDE_SIGN[s_one] * H * Y
    c_dir = jnp.where(scen == 0, c_single, fr.mid)
    close_dir = jnp.where(scen == 0, jnp.where(s_one == 0, CLOSE_L, CLOSE_R), CLOSE_BOTH)
    direct = _stack([((c_dir - e * X - d * Z, fr.rg), NONE), ((c_dir - e * X, fr.rg), NONE), ((c_dir, fr.rg), -1),
                     ((c_dir, fr.rg), RELIEVE)])
    return direct[0], direct[1], direct[2].at[2].set(close_dir)


def _plan_greater(fr: _PlanFrame, close_m, close_f):
    """Separation greater: line up with the movable receptacle and capture it, relieve,
    move halfway toward the fixed one relieving ahead, continue, capture it."""
    X, Z, e, d, rg = fr.x, fr.z, fr.e, fr.d, fr.rg
    c_m, c_final = fr.c_m, fr.c_final
    greater = _stack([((fr.mid - e * X - d * Z, rg), NONE), ((c_m - e * X - d * Z, rg), NONE),
                      ((c_m - e * X, rg), NONE), ((c_m, rg), -1), ((c_m, rg), RELIEVE),
                      ((0.5 * (c_m + c_final), rg), RELIEVE_AHEAD), ((c_final, rg), -2), ((c_final, rg), RELIEVE)])
    return greater[0], greater[1], greater[2].at[3].set(close_m).at[6].set(close_f)


def _plan_less(fr: _PlanFrame, close_m, close_f):
    """Separation less (fig. 22): seven maneuvers about the fixed end, pulling the
    movable receptacle out of the access way."""
    X, Y, Z, e, d, g, rg, sm = fr.x, fr.y, fr.z, fr.e, fr.d, fr.g, fr.rg, fr.sm
    th = sm * jnp.arcsin(d / (2 * H))  # roll about the fixed end lifts the movable end into the plane
    be = -sm * jnp.arcsin(e / (2 * H))  # yaw about the fixed end brings the movable fingers forward
    R2 = rg @ rot_x(th)
    R3 = rg @ rot_z(be) @ rot_x(th)
    R6 = rg @ rot_z(be)
    g_m_final = g[fr.f] + sm * 2 * H * Y
    local_m = jnp.array([0.0, 1.0, 0.0]) * sm * H
    gm = g[fr.m]
    less = _stack([((fr.mid - e * X - d * Z, rg), NONE), ((fr.c_m - e * X - d * Z, rg), NONE),
                   ((gm - e * X - R2 @ local_m, R2), NONE), ((gm - R3 @ local_m, R3), -1),
                   ((gm - R3 @ local_m, R3), RELIEVE), ((g_m_final - R3 @ local_m, R3), RELIEVE),
                   ((g_m_final - R6 @ local_m, R6), NONE), ((fr.c_final, rg), -2), ((fr.c_final, rg), RELIEVE)])
    return less[0], less[1], less[2].at[3].set(close_m).at[7].set(close_f)


def grasp_plan(cfg, row, ap):
    """Commanded poses (slots, 3) and (slots, 3, 3) and actions of the grasp sequence.

    Built from the stored estimates only (paper §5.2: the targets are no longer
    visible). Poses exclude the force-torque roll relief, added per slot.
    """
    Rg = ap.r_base  # pitch removed
    g = ap.est
    scen = row.scenario
    m = jnp.where(row.movable >= 0, row.movable, 0)
    f = 1 - m
    sm, sf = SIDE_SIGN[m], SIDE_SIGN[f]
    Y = Rg[:, 1]
    fr = _PlanFrame(rg=Rg, x=Rg[:, 0], y=Y, z=Rg[:, 2], e=C.POSE_E_RANGE_IN * IN, d=C.APPROACH_DEPTH_IN * IN,
                    g=g, m=m, f=f, sm=sm, sf=sf, mid=0.5 * (g[0] + g[1]), c_final=g[f] - sf * H * Y,
                    c_m=g[m] - sm * H * Y)
    close_m = jnp.where(m == 0, CLOSE_L, CLOSE_R)
    close_f = jnp.where(f == 0, CLOSE_L, CLOSE_R)
    direct = _plan_direct(fr, row, scen)
    plans = [direct, direct, _plan_greater(fr, close_m, close_f), _plan_less(fr, close_m, close_f)]
    out = jax.tree.map(lambda *xs: jnp.stack(xs), *plans)
    return jax.tree.map(lambda x: x[scen], out)


class GraspState(NamedTuple):
    """Controller and bookkeeping state of the grasp sequence."""

    slot: jnp.ndarray
    roll_offset: jnp.ndarray
    captured: jnp.ndarray  # (2,)
    done: jnp.ndarray
    failure: jnp.ndarray
    capture_err: jnp.ndarray  # (2, 3) [m] at each finger close
    n_assist: jnp.ndarray
    n_abort: jnp.ndarray
    peak_torque: jnp.ndarray
    robot_time: jnp.ndarray
    collided: jnp.ndarray
    misalign_deg: jnp.ndarray  # (2,) strut-to-receptacle axis angle after the last move
    capture_margin: jnp.ndarray  # (2,) normalised capture margin at each close (limit state; +inf: none)
    min_clearance: jnp.ndarray  # smallest end-effector-to-strut clearance after a move [m]
    joint_margin: jnp.ndarray  # 1 - misalignment / tolerance at the joint mating check (+inf: not checked)


def grasp_init(ap) -> GraspState:
    """Grasp state after an approach (failed approaches are already done)."""
    return GraspState(slot=jnp.zeros((), jnp.int32), roll_offset=jnp.zeros(()), captured=jnp.zeros(2, bool),
                      done=ap.mode != 2, failure=ap.failure, capture_err=jnp.zeros((2, 3)),
                      n_assist=jnp.zeros((), jnp.int32), n_abort=jnp.zeros((), jnp.int32),
                      peak_torque=jnp.zeros(()), robot_time=jnp.zeros(()), collided=jnp.zeros((), bool),
                      misalign_deg=jnp.zeros(2), capture_margin=jnp.full(2, jnp.inf),
                      min_clearance=jnp.asarray(FAR_CLEARANCE, jnp.float32), joint_margin=jnp.full((), jnp.inf))


def grasp_command(cfg, plan, gs: GraspState, row):
    """The commanded pose of the current slot, with the accumulated roll relief.

    The relief rolls the wrist about the end that is still free (the fixed
    receptacle's end): the captured end stays where the movable receptacle's arc
    holds it, and the free end comes back level with its stored target.
    """
    ps, rs, _ = plan
    k = jnp.minimum(gs.slot, GRASP_SLOTS - 1)
    free = 1 - jnp.maximum(row.movable, 0)
    end_local = SIDE_SIGN[free] * H * jnp.array([0.0, 1.0, 0.0])
    end = ps[k] + rs[k] @ end_local
    r = rs[k] @ rot_x(gs.roll_offset)
    return end - r @ end_local, r


def _roll_relief(cfg, gs: GraspState, act, row, torque):
    """Roll relief with the wrist force-torque reading (paper §5.2).

    The torque about X says how far the end-effector is twisted on the wrist
    (q = -tau / k, with the controller's nominal roll stiffness); the wrist is rolled
    about the free end by RELIEF_GAIN x q (twice that when relieving ahead).

    Returns:
        ``(relieve, roll_offset)``: whether this slot relieves, and the new offset.
    """
    one_held = jnp.sum(gs.captured & row.has_rec) == 1
    relieve = ((act == RELIEVE) | (act == RELIEVE_AHEAD)) & cfg.relieve_roll & one_held
    twist = -torque[0] / cfg.ee_roll_stiffness
    gain = RELIEF_GAIN * jnp.where(act == RELIEVE_AHEAD, RELIEF_AHEAD_FACTOR, 1.0)
    return relieve, gs.roll_offset + jnp.where(relieve, gain * twist, 0.0)


class CloseRequest(NamedTuple):
    """The finger pairs a slot closes and where (what the plant's contact physics needs)."""

    closing: jnp.ndarray  # (2,) pairs closing on a receptacle in this slot
    absent: jnp.ndarray  # (2,) of those, the ones whose cross-fire sensor reads nothing
    assist_ok: jnp.ndarray  # the operator's repositioning of this slot succeeds
    assisted: jnp.ndarray  # (2,) pairs the operator put onto their receptacles
    rel_eff: jnp.ndarray  # (2, 3) groove minus finger centre each pair closes at [m]


def close_request(cfg, params, plan, row, gs: GraspState, sense, key) -> CloseRequest:
    """Which finger pairs close after this slot's move, and at what offset.

    The controller closes the pairs its sequence closes here; a pair whose
    cross-fire beam reads nothing calls the operator (paper §6), who may put the
    fingers on the receptacle, leaving ``operator_assist_residual_in``. The
    plant then closes the fingers with contact physics at ``rel_eff``.
    """
    _, _, acts = plan
    k = jnp.minimum(gs.slot, GRASP_SLOTS - 1)
    act = jnp.where(gs.done, NONE, acts[k])
    rel = sense["rel"]
    beam = S.crossfire(cfg, rel)
    closing = jnp.array([(act == CLOSE_L) | (act == CLOSE_BOTH), (act == CLOSE_R) | (act == CLOSE_BOTH)])
    closing = closing & row.has_rec & ~gs.captured
    absent = closing & ~beam
    assist_ok, assisted, residual = O.manual_assist(cfg, params, gs.slot, absent, key)
    rel_eff = jnp.where(assisted[:, None], residual, rel)
    return CloseRequest(closing, absent, assist_ok, assisted, rel_eff)


def grasp_after_move(cfg, params, plan, row, gs: GraspState, sense, key):
    """Decide after the slot's move, from what the sensors report.

    Args:
        cfg: Static configuration.
        params: Episode parameters (operator draws).
        plan: From :func:`grasp_plan`.
        row: Install-table row.
        gs: Grasp state.
        sense: Dict from the plant after the move: ``rel`` (2, 3) true groove minus
            finger centre in the end-effector frame (for the cross-fire bits and
            the outcome), ``torque`` (3,) wrist torque in the sensor frame,
            ``clocking`` (2,) [rad] rotation of each receptacle about the strut axis
            against the end-effector (the joint-mating error), ``clearance`` [m]
            to the nearest pre-installed strut, ``move_time``, and for the pairs
            :func:`close_request` closes, ``seated`` (2,) (the contact physics'
            capture) and ``capture_margin`` (2,) (its normalised distance to the
            capture zone's boundary, :func:`asal_batch.plants.capture_table.capture_margin`).
        key: PRNG key.

    Returns:
        ``(grasp_state, activate)`` where ``activate`` (2,) switches on capture.
    """
    _, _, acts = plan
    k = jnp.minimum(gs.slot, GRASP_SLOTS - 1)
    act = jnp.where(gs.done, NONE, acts[k])
    req = close_request(cfg, params, plan, row, gs, sense, key)
    closing, absent = req.closing, req.absent
    capture, missed, abort, miss_axis = S.verify_capture(cfg, closing, absent, req.assist_ok, sense["seated"],
                                                         req.rel_eff)
    capture_err = jnp.where(closing[:, None], sense["rel"], gs.capture_err)
    closed = capture | missed
    capture_margin = jnp.where(closed, sense["capture_margin"], gs.capture_margin)
    relieve, roll_offset = _roll_relief(cfg, gs, act, row, sense["torque"])
    captured = gs.captured | capture
    last = gs.slot >= GRASP_SLOTS - 1
    all_captured = jnp.all(captured | ~row.has_rec)
    sense = dict(sense, collided=sense["clearance"] < 0)
    failure, mis = S.grasp_failure(cfg, gs.failure, row, sense, missed, miss_axis, abort, all_captured, last)
    done = gs.done | last | (failure != 0)
    # The joint mating check's margin (paper §4), where grasp_failure makes the check.
    joint = jnp.min(jnp.where(row.has_rec, 1.0 - mis / cfg.joint_tolerance_deg, jnp.inf))
    joint_margin = jnp.where(all_captured & last, joint, gs.joint_margin)
    step_time = jnp.where(gs.done, 0.0, sense["move_time"] + cfg.finger_time * jnp.any(closing)
                          + cfg.relieve_time * relieve
                          + O.intervention_time(cfg, jax.random.fold_in(key, 6), jnp.any(absent)))
    return gs._replace(
        slot=gs.slot + 1, roll_offset=roll_offset, captured=captured, done=done, failure=failure,
        capture_err=capture_err, n_assist=gs.n_assist + jnp.sum(req.assisted), n_abort=gs.n_abort + abort,
        peak_torque=jnp.maximum(gs.peak_torque, jnp.where(gs.done, 0.0, jnp.abs(sense["torque"][0]))),
        robot_time=gs.robot_time + step_time, collided=gs.collided | sense["collided"],
        misalign_deg=jnp.where(row.has_rec, mis, 0.0), capture_margin=capture_margin,
        min_clearance=jnp.minimum(gs.min_clearance, sense["clearance"]), joint_margin=joint_margin), capture
