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
from asal_batch.plants.capture_table import axis_excess


def crossfire(cfg, rel):
    """Cross-fire beam of each finger pair (fig. 9): blocked by the receptacle body
    between the jaws.

    Args:
        cfg: Configuration (the open finger tips' clearance).
        rel: (2, 3) true groove minus finger centre in the end-effector frame [m].

    Returns:
        (2,) bool: the sensor reads a receptacle present.
    """
    return (jnp.abs(rel[:, 0]) <= 0.5 * C.RECEPTACLE_OUTER_DIAMETER_IN * IN) & \
        (jnp.abs(rel[:, 2]) <= 0.5 * cfg.finger_tip_clearance_in * IN) & \
        (jnp.abs(rel[:, 1]) <= C.CROSSFIRE_REACH_Y_IN * IN)


def verify_capture(cfg, closing, absent, assist_ok, seated, rel_eff):
    """What closing finger pairs do: capture a receptacle the close seated, or miss.

    The contact physics of the plant decided ``seated``; the fingers' closure
    sensors report it (a finger pair that closes on nothing, or stops on a
    shoulder, does not read closed on a receptacle).

    Args:
        cfg: Configuration (``capture_radius``, the zone the miss axis is judged against).
        closing: (2,) finger pairs closing on a receptacle in this slot.
        absent: (2,) of those, the ones whose cross-fire sensor reads nothing.
        assist_ok: The operator's repositioning of this slot succeeds.
        seated: (2,) the close left the receptacle seated in the vee (plant physics).
        rel_eff: (2, 3) the offset each pair closed at [m] (after an assist, its residual).

    Returns:
        ``(capture, missed, abort, miss_axis)``: the captures, the misses, the
        operator's abort (an absent receptacle not repositioned) and the tool axis
        (0 X, 1 Y, 2 Z) a miss was furthest out along, against the zone's half-widths.
    """
    closes = closing & ~(absent & ~assist_ok)
    capture = closes & seated
    missed = closes & ~seated
    abort = jnp.any(absent & ~assist_ok)
    excess = axis_excess(cfg.capture_radius, rel_eff)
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
