"""The operator's part in the procedure (paper §6, §7), from per-episode draws.

At the VAP, when one of two expected targets is located, the operator is asked to
confirm it and may spot a wrong (far-side) target. When nothing is identified the
operator places a graphic overlay on the digitised image (remote manual mode), as
for a target not identified in the final images at pose E. During the grasp,
when the cross-fire sensors find no receptacle, the operator repositions the
fingers or aborts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asal_batch import constants as C
from asal_batch.guidance.frames import CAM_POS, CAM_ROT, IN


def confirm_at_vap(cfg, params, at_vap, two, n_have, have, wrong):
    """The operator's confirmation of a single located target at the VAP (paper §7).

    Returns:
        ``(confirm, caught, have)``: the operator was asked, caught a wrong target,
        and the estimates kept (a caught wrong target is dropped; the overlay
        re-identifies it).
    """
    confirm = at_vap & two & (n_have == 1)
    caught = confirm & jnp.any(wrong & have) & (params.operator_u[0] < cfg.operator_confirm_catch)
    have = jnp.where(caught, have & ~wrong, have)
    return confirm, caught, have


def overlay_estimates(owns, k_op, p_cmd, r_cmd, offset_gt):
    """Groove estimates from the operator's overlay on each camera image (paper §6).

    The overlay is placed on the camera image: a measurement in the camera frame
    like the pose estimator's, converted the same way.
    """
    op_cam = owns.true_position + C.OPERATOR_OVERLAY_SIGMA_IN * IN * jax.random.normal(k_op, (2, 3))
    op_tool = jnp.einsum("ij,sj->si", jnp.asarray(CAM_ROT), op_cam) + jnp.asarray(CAM_POS)
    return p_cmd + op_tool @ r_cmd.T + offset_gt


def manual_identification(row, owns, active, searching, at_e, found, caught, n_have, manual_est, est, have,
                          wrong):
    """Remote manual mode (paper §6) and the final images at pose E (§5.1).

    With nothing located, or a wrong target caught, the operator's overlay places
    the targets in view. At pose E the targets are processed a final time and
    stored: a target not identified in that image is placed by the overlay.

    Returns:
        ``(est, have, wrong, placed, n_have, fail_nf)``: the updated estimates, the
        sides the overlay placed, the number of expected targets located, and
        whether the approach fails with no target found.
    """
    none = active & (n_have == 0) & ~searching
    overlay_ok = owns.in_view & row.has_rec
    stale = at_e & row.has_rec & ~found
    manual = none | caught | stale
    placed = (manual & overlay_ok & (row.has_rec & (~found | caught)))
    est = jnp.where(placed[:, None], manual_est, est)
    have = jnp.where(stale, placed, have)
    have = jnp.where(manual & ~stale, have | overlay_ok, have)
    wrong = jnp.where(placed, False, wrong)
    n_have = jnp.sum(have & row.has_rec)
    fail_nf = (jnp.any(manual) & (n_have == 0)) | jnp.any(stale & ~placed)
    return est, have, wrong, placed, n_have, fail_nf


def manual_assist(cfg, params, slot, absent):
    """Manual assistance when a cross-fire sensor finds no receptacle (paper §6).

    Returns:
        ``(assist_ok, assisted)``: whether the operator's repositioning of this
        slot succeeds, and the finger pairs it puts onto their receptacles.
    """
    assist_ok = params.operator_u[1 + jnp.minimum(slot, 4)] < cfg.operator_assist_success
    assisted = absent & assist_ok
    return assist_ok, assisted
