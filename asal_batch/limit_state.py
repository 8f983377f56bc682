"""The continuous limit state of an episode: how close it came to failing.

``limit_state`` is the smallest normalised margin left over the checks that
decide success: >= 0 for an episode that installed its strut, < 0 for one that
failed, and near 0 for one that nearly did. Studies read it to see margins that
a success rate hides; rare-event methods steer their samples with it.

Each term is 1 at a comfortable margin, 0 on the check's threshold and negative
beyond it; a check the episode never reached has no term (NaN in its column):

* ``ls_capture``: at every finger close, ``1 - |s| / r(s_hat)``, the offset the
  pair closed at scaled per tool axis by the paper's capture half-widths
  (±0.55, ±0.25, ±0.8 in) against the boundary radius of the contact physics'
  capture zone in that direction (:func:`asal_batch.plants.capture_table.capture_margin`);
  the smallest over the closes.
* ``ls_joint``: at the joint mating check (paper §4), ``1 - angle / tolerance``,
  the worst receptacle's strut-to-receptacle clocking against the 2 deg tolerance.
* ``ls_clearance``: the smallest end-effector-to-strut surface clearance at any
  pose of the approach, the search and the grasp, divided by
  :data:`CLEARANCE_SCALE_IN` (negative: contact, a collision).
* ``ls_procedure``: the outcomes with no distance to measure: -1 for a target
  not found, an operator abort or a step limit, else +1 (which also caps
  ``limit_state`` at 1).

An episode retried from the VAP (paper §6) reports the margins of its last attempt,
the one that decided it.
"""

from __future__ import annotations

import numpy as np

from asal_batch import constants as C
from asal_batch.guidance.failure import Failure

#: Clearance that counts as a full margin [in]. choice: 0.25 in, the paper's measured
#: translational accuracy (§3): a strut one accuracy away is as safe as the check can say.
CLEARANCE_SCALE_IN = 0.25
#: Failures decided without a distance: their term is -1.
DISCRETE_FAILURES = (Failure.TARGET_NOT_FOUND, Failure.ABORTED_BY_OPERATOR, Failure.STEP_LIMIT)
#: Columns of the outcome table, in order.
COLUMNS = ("limit_state", "ls_capture", "ls_joint", "ls_clearance", "ls_procedure")


def limit_state_columns(root_failure: np.ndarray, capture_margin: np.ndarray, joint_margin: np.ndarray,
                        clearance_m: np.ndarray) -> dict:
    """The limit state and its terms, one value per episode (host arrays).

    Args:
        root_failure: (B,) failure codes before a wrong target relabels them (the
            check that failed, :class:`~asal_batch.guidance.failure.Failure`).
        capture_margin: (B, 2) capture margin at each pair's close (+inf: no close).
        joint_margin: (B,) joint mating margin (+inf: not checked).
        clearance_m: (B,) smallest clearance to a pre-installed strut [m].

    Returns:
        ``{column: (B,) array}`` for :data:`COLUMNS`; NaN where a check was not reached.
    """
    capture = np.min(capture_margin, axis=1)
    clearance = clearance_m / (CLEARANCE_SCALE_IN * C.INCH)
    procedure = np.where(np.isin(root_failure, [int(f) for f in DISCRETE_FAILURES]), -1.0, 1.0)
    terms = np.stack([capture, joint_margin, clearance, procedure])
    return {
        "limit_state": np.min(terms, axis=0),
        "ls_capture": np.where(np.isfinite(capture), capture, np.nan),
        "ls_joint": np.where(np.isfinite(joint_margin), joint_margin, np.nan),
        "ls_clearance": clearance,
        "ls_procedure": procedure,
    }
