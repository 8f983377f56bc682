"""Supervision of the grasp sequence (paper §4, §6): verification before the
fingers close, the capture zone, and the failure decided after each move.

Before closing fingers the cross-fire sensors verify that the receptacle is
inside the capture envelope; a finger pair closing on a receptacle outside the
capture zone misses it. Once every receptacle is held, the joint mating is
checked against its tolerance.
"""

from __future__ import annotations

import jax.numpy as jnp

from asal_batch import constants as C
from asal_batch.guidance.failure import Failure
from asal_batch.guidance.frames import IN


def crossfire(rel):
    """Cross-fire beam of each finger pair (fig. 9): blocked by the receptacle body
    between the jaws.

    Args:
        rel: (2, 3) true groove minus finger centre in the end-effector frame [m].

    Returns:
        (2,) bool: the sensor reads a receptacle present.
    """
    return (jnp.abs(rel[:, 0]) <= 0.5 * C.RECEPTACLE_OUTER_DIAMETER_IN * IN) & \
        (jnp.abs(rel[:, 2]) <= 0.5 * C.FINGER_TIP_CLEARANCE_IN * IN) & \
        (jnp.abs(rel[:, 1]) <= C.CROSSFIRE_REACH_Y_IN * IN)


def verify_capture(cfg, rel, closing, absent, assist_ok, assisted, residual):
    """What closing finger pairs do: capture inside the capture zone, or miss.

    Args:
        cfg: Configuration (the capture margins).
        rel: (2, 3) true groove minus finger centre [m].
        closing: (2,) finger pairs closing on a receptacle in this slot.
        absent: (2,) of those, the ones whose cross-fire sensor reads nothing.
        assist_ok: The operator's repositioning of this slot succeeds.
        assisted: (2,) finger pairs the operator put onto their receptacles.
        residual: (2, 3) the error those pairs are left with [m] (operator.manual_assist).

    Returns:
        ``(capture, missed, abort, miss_axis)``: the captures, the misses, the
        operator's abort (an absent receptacle not repositioned) and the tool axis
        (0 X, 1 Y, 2 Z) a miss was furthest outside.
    """
    margins = jnp.array([cfg.capture_margin_x_in, cfg.capture_margin_y_in, cfg.capture_margin_z_in]) * IN
    rel_eff = jnp.where(assisted[:, None], residual, rel)
    inside = jnp.all(jnp.abs(rel_eff) <= margins, axis=-1)
    capture = closing & ~(absent & ~assist_ok) & inside
    missed = closing & ~(absent & ~assist_ok) & ~inside
    abort = jnp.any(absent & ~assist_ok)
    excess = jnp.abs(rel_eff) / margins
    miss_axis = jnp.argmax(jnp.where(missed[:, None], excess, -1.0).max(axis=0))
    return capture, missed, abort, miss_axis


def grasp_failure(cfg, failure, row, sense, missed, miss_axis, abort, all_captured, last):
    """The failure after a grasp move (the first one decided stays).

    Capture misses and an abort first; then, at the last slot, the joint mating
    check once every receptacle is held (paper §4: 2 deg about the strut axis) or
    the step limit when one is not; a collision at any slot.

    Returns:
        ``(failure, misalign_deg)``: the failure code and each receptacle's
        strut-to-receptacle axis angle [deg].
    """
    failure = jnp.where(jnp.any(missed) & (failure == 0), int(Failure.CAPTURE_MISS_X) + miss_axis, failure)
    failure = jnp.where(abort & (failure == 0), int(Failure.ABORTED_BY_OPERATOR), failure)
    mis = jnp.degrees(sense["clocking"])
    mis_bad = jnp.any((mis > cfg.joint_tolerance_deg) & row.has_rec) & all_captured & last
    failure = jnp.where(mis_bad & (failure == 0), int(Failure.JOINT_MISALIGNMENT), failure)
    failure = jnp.where(last & ~all_captured & (failure == 0), int(Failure.STEP_LIMIT), failure)
    failure = jnp.where(sense["collided"] & (failure == 0), int(Failure.COLLISION), failure)
    return failure, mis
