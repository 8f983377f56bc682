"""The paper's guidance procedure for one episode, in pure JAX (vmapped by callers).

Approach and search (paper §4, §5.1, §7) are exact kinematics; the grasp
sequence (§5.2, §6) is a fixed schedule of *slots*, one robot move each, whose
physics is stepped by a plant (MJX or the C engine) between the controller's
decisions. The controller only uses what the laboratory's sensors report:
pose estimates from the camera model, the cross-fire bits and the wrist
force-torque reading. The truth (true tool pose, receptacle positions) is used
only by the sensor model, the plant and the outcome bookkeeping.

This module is the procedure's one entry point; each phase lives in its own
module of :mod:`asal_batch.guidance`:

* :mod:`~asal_batch.guidance.frames` -- tool-frame kinematics, the camera mount,
  the robot's true pose;
* :mod:`~asal_batch.guidance.approach` -- the vision-guided approach VAP -> pose E;
* :mod:`~asal_batch.guidance.search` -- the target search (§7);
* :mod:`~asal_batch.guidance.alignment` -- the alignment calculations (§4);
* :mod:`~asal_batch.guidance.operator` -- the operator's confirmation, overlay and
  manual assistance (§6, §7);
* :mod:`~asal_batch.guidance.grasp` -- the grasp sequences and the roll relief (§5.2);
* :mod:`~asal_batch.guidance.supervisor` -- cross-fire verification, capture zone,
  failure decisions (§4, §6);
* :mod:`~asal_batch.guidance.collision` -- the end-effector against pre-installed struts;
* :mod:`~asal_batch.guidance.failure` -- the failure codes and their messages.

All poses are in the install frame (the strut's nominal goal tool frame).
"""

from __future__ import annotations

from asal_batch.guidance.alignment import alignment
from asal_batch.guidance.approach import (
    APPROACH_TICKS,
    ApproachConsts,
    ApproachState,
    TickPose,
    approach,
    approach_active,
    approach_consts,
    approach_finish,
    approach_init,
    approach_keys,
    noise_sense,
    tick_decide,
    tick_pose,
)
from asal_batch.guidance.collision import EE_PROXIES, EE_PROXY_RADIUS, STRUT_RADIUS, clearance, collides, segment_distance
from asal_batch.guidance.failure import FAILURE_MESSAGES, Failure
from asal_batch.guidance.frames import (
    CAM_POS,
    CAM_ROT,
    H,
    IN,
    SIDE_SIGN,
    aim,
    camera_true,
    pitch_up,
    robot_true_pose,
    rot_x,
    rot_z,
    rotvec,
)
from asal_batch.guidance.grasp import (
    CLOSE_BOTH,
    CLOSE_L,
    CLOSE_R,
    GRASP_SLOTS,
    NONE,
    RELIEF_AHEAD_FACTOR,
    RELIEF_GAIN,
    RELIEVE,
    RELIEVE_AHEAD,
    CloseRequest,
    GraspState,
    close_request,
    grasp_after_move,
    grasp_command,
    grasp_init,
    grasp_plan,
)
from asal_batch.guidance.search import search_step

__all__ = [
    "APPROACH_TICKS", "ApproachConsts", "ApproachState", "TickPose", "approach", "approach_active",
    "approach_consts", "approach_finish", "approach_init", "approach_keys", "noise_sense", "tick_decide",
    "tick_pose", "alignment", "EE_PROXIES", "EE_PROXY_RADIUS", "STRUT_RADIUS", "clearance", "collides", "segment_distance",
    "FAILURE_MESSAGES", "Failure", "CAM_POS", "CAM_ROT", "H", "IN", "SIDE_SIGN", "aim", "camera_true",
    "pitch_up", "robot_true_pose", "rot_x", "rot_z", "rotvec", "CLOSE_BOTH", "CLOSE_L", "CLOSE_R",
    "GRASP_SLOTS", "NONE", "RELIEF_AHEAD_FACTOR", "RELIEF_GAIN", "RELIEVE", "RELIEVE_AHEAD", "CloseRequest", "GraspState",
    "close_request", "grasp_after_move", "grasp_command", "grasp_init", "grasp_plan", "search_step",
]
