"""Why an episode failed: the outcome codes of the procedure and their messages.

Plain Python (no JAX), so tables and summaries can name failures without loading
the controller.
"""

from __future__ import annotations

import enum


class Failure(enum.IntEnum):
    """Why an episode failed (0: it did not)."""

    NONE = 0
    TARGET_NOT_FOUND = 1
    WRONG_TARGET = 2
    CAPTURE_MISS_X = 3
    CAPTURE_MISS_Y = 4
    CAPTURE_MISS_Z = 5
    JOINT_MISALIGNMENT = 6
    COLLISION = 7
    ABORTED_BY_OPERATOR = 8
    STEP_LIMIT = 9
    COLLISION_APPROACH = 10


FAILURE_MESSAGES = {
    Failure.NONE: "installed",
    Failure.TARGET_NOT_FOUND: "target not found from the VAP, by the search or by the operator",
    Failure.WRONG_TARGET: "guided onto the target on the far side of the node",
    Failure.CAPTURE_MISS_X: "receptacle outside the X capture zone when the fingers closed",
    Failure.CAPTURE_MISS_Y: "receptacle outside the Y (vee-groove) capture zone when the fingers closed",
    Failure.CAPTURE_MISS_Z: "receptacle outside the Z capture zone when the fingers closed",
    Failure.JOINT_MISALIGNMENT: "strut and receptacle axes beyond the 2 deg joint mating tolerance",
    Failure.COLLISION: "end-effector struck a pre-installed strut during the grasp",
    Failure.ABORTED_BY_OPERATOR: "operator aborted the installation",
    Failure.STEP_LIMIT: "procedure did not finish within its step limit",
    Failure.COLLISION_APPROACH: ("end-effector or a camera housing touched a pre-installed strut during the "
                                 "approach or the search, which stopped the robot (not recovered)"),
}
