"""The operator's part in the procedure (paper §6, §7), a human with errors.

At the VAP, when one of two expected targets is located, the operator is asked to
confirm it and spots a wrong (far-side) target with probability
``operator_confirm_catch`` (the rest of the time a wrong target is accepted and
guides the grasp). When nothing is identified the operator places a graphic
overlay on the digitised image (remote manual mode), as for a target not
identified in the final images at pose E: the overlay is off by
``operator_overlay_px`` on the image, which the pinhole camera turns into an
error that grows with range (laterally as the range, in range as its square).
During the grasp, when the cross-fire sensors find no receptacle, the operator
repositions the fingers (succeeding with probability ``operator_assist_success``,
leaving a residual ``operator_assist_residual_in`` per axis that the capture
zone then judges) or aborts. Every request waits for the operator (an
exponential wait of mean ``operator_response_time``) and takes ``operator_time``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch.guidance.frames import CAM_POS, CAM_ROT, IN
from asal_batch.sensing import camera as cam_model

#: Half-size of the target pattern the overlay is scaled to: its farthest dot from
#: the centre [m] (the operator matches the overlay's size to the dots' spread).
PATTERN_RADIUS = float(np.max(np.linalg.norm(np.asarray(C.TARGET_DOTS_IN), axis=1))) * IN
#: Most requests the operator answers per step (a confirmation, an overlay, a collision abort).
MAX_REQUESTS = 3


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


def overlay_camera(cfg, intr, true_cam, key):
    """The target position the operator's overlay reports, in the camera frame.

    The operator sets the overlay's centre on the target's image and its size to
    the dots' spread, each off by ``operator_overlay_px`` (standard deviation per
    image axis, and of the size at the pattern's edge). Back through the pinhole
    model, a centre off by ``e`` px moves the target ``e z / f`` sideways, and a
    size off by ``e`` px moves it ``z^2 e / (f R)`` in range: the error grows with
    range.

    Args:
        cfg: Configuration (``operator_overlay_px``).
        intr: Camera intrinsics.
        true_cam: (..., 3) true target centres in the camera frame [m].
        key: PRNG key.

    Returns:
        (..., 3) the overlay's target centres in the camera frame [m].
    """
    k_c, k_s = jax.random.split(key)
    shape = true_cam.shape[:-1]
    z = jnp.maximum(true_cam[..., 2], 1e-3)  # a target behind the camera is never overlaid
    pix = cam_model.project(true_cam.at[..., 2].set(z), intr) + \
        cfg.operator_overlay_px * jax.random.normal(k_c, shape + (2,))
    size_px = intr.f_px * PATTERN_RADIUS / z
    size_op = jnp.maximum(size_px + cfg.operator_overlay_px * jax.random.normal(k_s, shape), 1.0)
    z_op = intr.f_px * PATTERN_RADIUS / size_op
    xy = (pix - jnp.array([intr.cx, intr.cy])) / intr.f_px * z_op[..., None]
    return jnp.concatenate([xy, z_op[..., None]], axis=-1)


def overlay_estimates(cfg, intr, owns, k_op, p_cmd, r_cmd, offset_gt):
    """Groove estimates from the operator's overlay on each camera image (paper §6).

    The overlay is placed on the camera image (:func:`overlay_camera`): a
    measurement in the camera frame like the pose estimator's, converted the same
    way (nominal mount, commanded pose).
    """
    op_cam = overlay_camera(cfg, intr, owns.true_position, k_op)
    op_tool = jnp.einsum("ij,sj->si", jnp.asarray(CAM_ROT), op_cam) + jnp.asarray(CAM_POS)
    return p_cmd + op_tool @ r_cmd.T + offset_gt


def intervention_time(cfg, key, n_requests):
    """Robot time of the operator's interventions in one step [s].

    Each request waits for the operator (exponential, mean
    ``operator_response_time``) and then takes ``operator_time``.

    Args:
        cfg: Configuration.
        key: PRNG key of the step.
        n_requests: Requests made in this step (at most :data:`MAX_REQUESTS`).
    """
    waits = cfg.operator_response_time * jax.random.exponential(key, (MAX_REQUESTS,))
    asked = jnp.arange(MAX_REQUESTS) < n_requests
    return jnp.sum(jnp.where(asked, waits + cfg.operator_time, 0.0))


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


def manual_assist(cfg, params, slot, absent, key):
    """Manual assistance when a cross-fire sensor finds no receptacle (paper §6).

    The operator's repositioning succeeds with probability
    ``operator_assist_success``; it leaves the finger pair off its groove by a
    residual of ``operator_assist_residual_in`` per tool axis, which the capture
    zone then judges like any other error.

    Returns:
        ``(assist_ok, assisted, residual)``: whether the operator's repositioning
        of this slot succeeds, the finger pairs it puts onto their receptacles,
        and their residual groove-minus-finger error (2, 3) [m].
    """
    assist_ok = params.operator_u[1 + jnp.minimum(slot, 4)] < cfg.operator_assist_success
    assisted = absent & assist_ok
    residual = cfg.operator_assist_residual_in * IN * jax.random.normal(jax.random.fold_in(key, 5), (2, 3))
    return assist_ok, assisted, residual
