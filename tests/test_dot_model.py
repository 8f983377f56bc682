"""Tests of the dot-level camera model (``NoiseModelParams.dot_model = 1``).

The dot-level model projects each fabricated dot through the true camera pose
and solves the planar pose the way the OpenCV pipeline does
(``planar_pose.planar_pose``, IPPE in JAX). Checked here: the JAX estimator against
``cv2.solvePnPGeneric`` itself, the noise it draws against the spread it
reports, the bias of a fabricated target, and that ``dot_model = 0`` leaves the
target-level model's draws untouched. Each stochastic test states its seed and
tolerance.
"""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.sensing import camera as cam
from asal_batch import sensing as N
from asal_batch.vision import pipeline as P

INCH = C.INCH
EYE = jnp.eye(3)
ORIGIN = jnp.zeros(3)


def _rot(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    return (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))


def random_views(n: int, seed: int):
    """Targets 5.75-12 in away, up to 1 in off axis, tilted up to 15 deg, dots off by 0.03 in."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        r = _rot(*np.radians(rng.uniform(-15, 15, 3)))
        # Face the camera: u ~ +x, v ~ -y, normal ~ -z, then tilt.
        base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T
        frame = r @ base
        p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(5.75, 12.0)]) * INCH
        dots = rng.normal(0.0, 0.03 * INCH, (len(C.TARGET_DOTS_IN), 2))
        mask = rng.normal(0.0, 0.03 * INCH, 2)
        out.append((p, frame[:, 0], frame[:, 1], frame[:, 2], dots, mask))
    return out


_pose = jax.jit(lambda p, u, v, d, m: N.planar_pose(N.dot_image_points(p, u, v, d, m)))


def test_planar_pose_matches_opencv_ippe():
    """The JAX IPPE gives cv2's position within 2e-4 in and its reprojection error within 1e-3 px."""
    k = P.camera_matrix("12mm")
    f = float(k[0, 0])
    for p, u, v, _n, dots, mask in random_views(40, seed=3):
        uv = N.DOT_UV + dots + mask
        world = p + uv[:, 0:1] * u + uv[:, 1:2] * v
        px = world[:, :2] / world[:, 2:3] * f + k[:2, 2]
        _, _, tvecs, errs = cv2.solvePnPGeneric(P.OBJECT_POINTS, px, k, None, flags=cv2.SOLVEPNP_IPPE)
        t_cv = np.ravel(tvecs[0])
        t_jx, rms = _pose(jnp.asarray(p, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32),
                          jnp.asarray(dots, jnp.float32), jnp.asarray(mask, jnp.float32))
        assert np.max(np.abs(np.asarray(t_jx) - t_cv)) / INCH < 2e-4
        assert abs(float(rms) * f - float(np.ravel(errs)[0])) < 1e-3


def test_perfect_target_solves_to_the_truth():
    """Exact images of a perfect target give the true centre (1e-5 in) and ~0 reprojection error."""
    for p, u, v, _n, _d, _m in random_views(10, seed=4):
        t, rms = _pose(jnp.asarray(p, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32),
                       None, None)
        assert np.max(np.abs(np.asarray(t) - p)) / INCH < 1e-5
        assert float(rms) * C.focal_px("12mm") < 1e-3


DOT_PARAMS = N.NoiseModelParams(dot_model=1.0, dot_sigma_px=0.3, fab_fit_limit_px=1.5, fab_fit_width=0.05)
_observe_keys = jax.jit(jax.vmap(
    lambda params, key, target, dots, mask: N.observe(params, key, ORIGIN, EYE, target,
                                                      N.variable_intensity(target.centre[2]),
                                                      cam.intrinsics("12mm"), dot_offsets=dots, mask_shift=mask),
    in_axes=(None, 0, None, None, None)))


def _target(p, u, v, n):
    return N.TargetView(*(jnp.asarray(x, jnp.float32) for x in (p, u, v, n)))


def test_dot_model_spread_matches_its_reported_sigma():
    """4,000 draws (seed 0): per-axis std within 8 % of position_sigma, mean within 0.005 in.

    The mean is not exactly zero: with noisy centroids IPPE sometimes keeps the
    mirror branch, whose centre sits a little off (the pipeline does the same);
    at 0.3 px of centroid noise that is about 0.002 in, a tenth of the 0.02 in
    the validation allows.
    """
    p, u, v, n, _d, _m = random_views(1, seed=5)[0]
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    zeros = jnp.zeros((len(C.TARGET_DOTS_IN), 2), jnp.float32)
    obs = _observe_keys(DOT_PARAMS, keys, _target(p, u, v, n), zeros, jnp.zeros(2, jnp.float32))
    det = np.asarray(obs.detected)
    assert det.mean() > 0.99
    err = np.asarray(obs.position - obs.true_position)[det]
    sd_model = np.asarray(obs.position_sigma)[det].mean(axis=0)
    sd = err.std(axis=0)
    assert np.all(np.abs(sd / sd_model - 1.0) < 0.08), (sd, sd_model)
    assert np.all(np.abs(err.mean(axis=0)) / INCH < 0.005)


def test_dot_model_carries_the_fabrication_bias():
    """The mean estimate of a fabricated target is the planar pose of its exact dot images (seed 1, 0.002 in)."""
    p, u, v, n, dots, mask = random_views(1, seed=6)[0]
    dots = jnp.asarray(dots / 3.0, jnp.float32)  # 0.01 in per dot: the fit is kept
    mask = jnp.asarray(mask, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    obs = _observe_keys(DOT_PARAMS, keys, _target(p, u, v, n), dots, mask)
    det = np.asarray(obs.detected)
    est = np.asarray(obs.position)[det]
    exact, _ = _pose(*(jnp.asarray(x, jnp.float32) for x in (p, u, v)), dots, mask)
    bias = np.asarray(exact) - p
    assert np.max(np.abs(bias)) / INCH > 0.01  # the fabrication moves the estimate
    # Within 0.002 in (the branch-choice bias of the noisy solve, see above).
    assert np.all(np.abs(est.mean(axis=0) - np.asarray(exact)) / INCH < 0.002)


def test_badly_fabricated_target_is_rejected():
    """Dots 0.1 in off give a reprojection error far above 1.5 px: the fit is rejected (seed 2)."""
    p, u, v, n, dots, mask = random_views(1, seed=7)[0]
    keys = jax.random.split(jax.random.PRNGKey(2), 200)
    obs = _observe_keys(DOT_PARAMS, keys, _target(p, u, v, n), jnp.asarray(dots * 10 / 3, jnp.float32),
                        jnp.asarray(mask, jnp.float32))
    assert float(np.mean(np.asarray(obs.detected))) < 0.05


def test_dot_model_off_leaves_the_target_level_model_unchanged():
    """dot_model = 0: passing dot offsets changes nothing in the observation."""
    p, u, v, n, dots, mask = random_views(1, seed=8)[0]
    params = N.NoiseModelParams()
    key = jax.random.PRNGKey(3)
    tgt = _target(p, u, v, n)
    intr = cam.intrinsics("12mm")
    ref = N.observe(params, key, ORIGIN, EYE, tgt, 1.0, intr)
    got = N.observe(params, key, ORIGIN, EYE, tgt, 1.0, intr, dot_offsets=jnp.asarray(dots, jnp.float32),
                    mask_shift=jnp.asarray(mask, jnp.float32))
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---------------------------------------------------------------------------
# Housing-light exposure, apparent dot plane, saturated outliers
# ---------------------------------------------------------------------------
def _facing(p, tilt_x_deg=0.0):
    """A target at p (camera frame) facing the camera, turned about the camera x axis."""
    r = _rot(np.radians(tilt_x_deg), 0.0, 0.0)
    u, v = r @ np.array([1.0, 0, 0]), r @ np.array([0, -1.0, 0])
    return [jnp.asarray(x, jnp.float32) for x in (p, u, v)]


def test_exposure_model_off_is_the_centre_law():
    """exposure_model = 0: every exposure term is log_exposure of the centre."""
    params = N.NoiseModelParams()
    p, u, v = _facing(np.array([0.02, -0.01, 0.25]), 10.0)
    ex = N.exposure_terms(params, p, u, v, 0.7)
    ref = float(N.log_exposure(params, p, 0.7))
    for x in ex:
        assert float(x) == pytest.approx(ref, abs=1e-7)


def test_housing_light_exposure():
    """exposure_model = 1: E = 1 at the VAP on axis; falls off with range; uneven off axis; room light fixed."""
    params = N.NoiseModelParams(exposure_model=1.0)
    on_axis = N.exposure_terms(params, *_facing(np.array([0.0, 0.0, 12.0 * INCH])), 1.0)
    assert float(on_axis.centre) == pytest.approx(0.0, abs=1e-5)
    near = N.exposure_terms(params, *_facing(np.array([0.0, 0.0, 7.5 * INCH])), 1.0)
    # Brighter at 7.5 in, but less than the inverse square (the lamps' own
    # attenuation and spread, the fixed room light).
    assert 0.5 * math.log((12 / 7.5) ** 2) < float(near.centre) < math.log((12 / 7.5) ** 2)
    # 1.5 in off axis and turned 20 deg: the dots are lit unevenly.
    off = N.exposure_terms(params, *_facing(np.array([0.0, 1.5 * INCH, 9.0 * INCH]), 20.0), 1.0)
    assert float(off.lit) < float(off.bleed) <= float(off.peak)
    assert float(off.peak) - float(off.lit) > 0.02
    # Twice the housing light: less than twice the exposure (the room light does not scale).
    dbl = N.exposure_terms(params, *_facing(np.array([0.0, 0.0, 12.0 * INCH])), 2.0)
    assert 0.9 * math.log(2.0) < float(dbl.centre) < math.log(2.0)


def test_exposure_matches_the_rendered_lights(install5_shooter):
    """The model's per-dot exposures are the render's dot radiance (install 5, both sides, 12 and 7.5 in).

    Rendered radiance of each dot (mean over the inner 60 % of its image disc,
    lights at intensity 1) over the model's exposure is the radiance of the
    model's reference (exposure 1) within 3 % for every dot; the centre law
    (``exposure_model`` = 0) misses by up to 20 % here.
    """
    ref = float(N.reference_radiance())
    f = C.focal_px("12mm")
    yy, xx = np.mgrid[0:C.IMAGE_HEIGHT_PX, 0:C.IMAGE_WIDTH_PX]
    ratios = []
    sh = install5_shooter
    sh.set_intensity(1.0)
    for side in sh.sides:
        sh.set_fabrication(side)  # perfect targets, whatever an earlier test left
    for range_in in (12.0, 7.5):
        sh.set_pose(sh.tool_pose(range_in))
        for side in sh.sides:
            rad = sh.radiance(side).mean(axis=2)
            fr = sh.target_frame(side)
            pos, rot = sh.camera(side)
            p_c, u_c, v_c = (fr["centre"] - pos) @ rot, fr["u"] @ rot, fr["v"] @ rot
            log_dots, _ = N.dot_log_exposures(jnp.asarray(p_c), jnp.asarray(u_c), jnp.asarray(v_c), 1.0)
            for j, d in enumerate(sh.dots_camera(side)):
                x = f * d[0] / d[2] + (C.IMAGE_WIDTH_PX - 1) / 2
                y = f * d[1] / d[2] + (C.IMAGE_HEIGHT_PX - 1) / 2
                r_px = 0.5 * f * C.TARGET_DOT_DIAMETER_IN * INCH / d[2]
                disc = (xx - x) ** 2 + (yy - y) ** 2 < (0.6 * r_px) ** 2
                ratios.append(float(rad[disc].mean()) / math.exp(float(log_dots[j])))
    ratios = np.array(ratios)
    assert np.max(np.abs(ratios / ref - 1.0)) < 0.03, ratios / ref


def test_apparent_dot_plane_moves_the_estimate_back():
    """dot_plane_offset_m = 0.1 mm: the noise-free estimate of a facing target is 0.1 mm farther (1 %)."""
    p, u, v = _facing(np.array([0.01, 0.005, 9.0 * INCH]))
    base = N.NoiseModelParams(dot_model=1.0, dot_sigma_px=1e-6)
    key = jax.random.PRNGKey(0)
    a, _, _ = N.dot_level_position(base, key, p, u, v, None, None, 0.0, C.focal_px("12mm"))
    b, _, _ = N.dot_level_position(base.replace(dot_plane_offset_m=1e-4), key, p, u, v, None, None, 0.0,
                                   C.focal_px("12mm"))
    step = np.asarray(b) - np.asarray(a)
    assert np.linalg.norm(step) == pytest.approx(1e-4, rel=0.01)
    assert step[2] > 0.99e-4


def test_saturated_images_draw_outliers():
    """dot_saturated_outlier_prob 0.4 at full saturation, outlier_scale 5: the error std grows by
    sqrt(1 - 0.4 + 0.4 * 25) = 3.26 (4,000 draws, seed 4, within 10 %); unsaturated images are unchanged."""
    p, u, v, n, _d, _m = random_views(1, seed=9)[0]
    tgt = _target(p, u, v, n)
    keys = jax.random.split(jax.random.PRNGKey(4), 4000)
    zeros = jnp.zeros((len(C.TARGET_DOTS_IN), 2), jnp.float32)
    base = DOT_PARAMS.replace(dot_sigma_px=0.05, outlier_scale=5.0)
    sd = {}
    for name, params in (("off", base), ("sat", base.replace(dot_saturated_outlier_prob=0.4, dot_outlier_exposure=1e-3)),
                         ("unsat", base.replace(dot_saturated_outlier_prob=0.4, dot_outlier_exposure=1e3))):
        obs = _observe_keys(params, keys, tgt, zeros, jnp.zeros(2, jnp.float32))
        det = np.asarray(obs.detected)
        sd[name] = np.asarray(obs.position - obs.true_position)[det].std(axis=0)
    assert np.all(np.abs(sd["sat"] / sd["off"] / math.sqrt(1 - 0.4 + 0.4 * 25) - 1.0) < 0.10), sd
    np.testing.assert_allclose(sd["unsat"], sd["off"], rtol=1e-6)


def test_saturated_noise_is_stronger_along_the_columns():
    """dot_saturated_column_ratio 2: saturated centroid noise along image y is about twice that along x,
    and the drawn errors follow the reported per-axis sigma (4,000 draws, seed 5, within 8 %)."""
    params = DOT_PARAMS.replace(dot_sigma_px=0.01, dot_saturated_sigma_px=0.3, dot_saturation_exposure=1e-3,
                                dot_saturation_width=0.02, dot_saturated_column_ratio=2.0)
    sx, sy = np.asarray(N.dot_sigma(params, 0.0, 0.0))
    assert sy / sx == pytest.approx(2.0, rel=0.01)
    p, u, v, n, _d, _m = random_views(1, seed=10)[0]
    keys = jax.random.split(jax.random.PRNGKey(5), 4000)
    zeros = jnp.zeros((len(C.TARGET_DOTS_IN), 2), jnp.float32)
    obs = _observe_keys(params, keys, _target(p, u, v, n), zeros, jnp.zeros(2, jnp.float32))
    det = np.asarray(obs.detected)
    err = np.asarray(obs.position - obs.true_position)[det]
    sd_model = np.asarray(obs.position_sigma)[det].mean(axis=0)
    assert np.all(np.abs(err.std(axis=0) / sd_model - 1.0) < 0.08), (err.std(axis=0), sd_model)
    iso = np.asarray(_observe_keys(params.replace(dot_saturated_column_ratio=1.0), keys, _target(p, u, v, n),
                                   zeros, jnp.zeros(2, jnp.float32)).position_sigma)[det].mean(axis=0)
    assert np.all(sd_model > iso)


def test_oversized_dot_bleeds_an_unevenly_lit_target():
    """The brightest dot past exposure_oversize bleeds the image even with the closest pair below exposure_bleed."""
    params = N.NoiseModelParams(exposure_bleed=1.3, exposure_bleed_width=0.03, exposure_oversize=1.4)
    pair, peak = jnp.log(1.2), jnp.log(1.6)
    _, off = N.detection_probabilities(params.replace(exposure_oversize=1e6), jnp.log(1.0), 0.0, pair, peak)
    _, on = N.detection_probabilities(params, jnp.log(1.0), 0.0, pair, peak)
    _, even = N.detection_probabilities(params, jnp.log(1.0), 0.0, pair, pair)
    assert float(off) < 0.1 and float(on) > 0.9 and float(even) < 0.1
    # Both failures are independent: p = 1 - (1 - p_pair)(1 - p_over).
    _, both = N.detection_probabilities(params, jnp.log(1.0), 0.0, jnp.log(1.3), jnp.log(1.4))
    assert float(both) == pytest.approx(0.75, abs=1e-5)
    # Larger dot images need more exposure to outgrow the size test, as the bloom's reach says.
    f_small, f_ref, f_big = (float(N.bloom_threshold_factor(jnp.log(s), N.OVERSIZE_REACH_RADII))
                             for s in (0.5, 1.0, 2.0))
    assert f_ref == pytest.approx(1.0) and f_small < 1.0 < f_big < 2.0
    # The bloom-reach law for the pair: the power-law exponent no longer acts.
    law = params.replace(bleed_reach_law=1.0, exposure_bleed_size_exponent=5.0, exposure_oversize=1e6)
    _, p_law = N.detection_probabilities(law, jnp.log(1.0), jnp.log(2.0), jnp.log(1.3))
    want = 1.3 * float(N.bloom_threshold_factor(jnp.log(2.0), N.PAIR_REACH_RADII))
    _, p_at = N.detection_probabilities(law, jnp.log(1.0), jnp.log(2.0), jnp.log(want))
    assert float(p_law) < 0.1 and float(p_at) == pytest.approx(0.5, abs=1e-4)


def test_oversize_constants_follow_the_camera_and_pipeline():
    """The reaches solve the pipeline's size test and the pair's gap on the CCD model's bloom ellipse."""
    from asal_batch.vision import ccd

    c, p = ccd.CCDParams(), P.PipelineParams()
    x = N.OVERSIZE_REACH_RADII
    assert (1.0 + x) * (1.0 + c.bloom_column_stretch * x) == pytest.approx(p.dot_size_range[1] ** 2)
    # The pair merges when blooms of PAIR_REACH_RADII (across the columns), stretched along
    # them, meet along the key-to-corner direction: check on the bloom ellipse directly.
    a = N.PAIR_REACH_RADII * N.DOT_RADIUS
    d = N.DOT_UV[N.BLEED_PAIR[1]] - N.DOT_UV[N.BLEED_PAIR[0]]
    t = d / np.linalg.norm(d)
    reach_along = a / math.sqrt(t[0] ** 2 + (t[1] / c.bloom_column_stretch) ** 2)
    assert 2.0 * reach_along == pytest.approx(N.BLEED_GAP)
    assert 0.8 < N.PAIR_REACH_RADII < 0.95


def test_bloom_common_moves_are_drawn_as_the_moments_say():
    """The bloom's common dot moves (scale and shift of the whole pattern, ``dot_bloom_common_*``).

    A table drawn from the dot-level model (``synthetic.synthetic_table``, seed 3,
    1,500 images at 10 in, lit so that the brightest dot is past the CCD's second
    bloom level) with almost no independent centroid noise: the errors divided by
    the moments' predicted std have a mean square of 1 per axis (within 0.15, about
    5 sampling sigma; with the moves off the errors are mostly float32 round-off
    of the pose solve, 1.06 / 1.33 / 0.95 there, so not checked), and their std is more
    than 5 times that of the same draws with the common moves off, so the draws
    do carry them. Below the first bloom
    level the weight is 0.
    """
    from asal_batch.vision.validation import likelihood as L
    from asal_batch.vision.validation import synthetic as S

    tv = _target([0.0, 0.0, 10.0 * INCH], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0])
    e1, e0 = (np.exp(np.asarray(N.dot_log_exposures(tv.centre, tv.u, tv.v, i)[0])).max() for i in (1.0, 0.0))
    intensity = float((1.15 - e0) / (e1 - e0))  # brightest dot at exposure 1.15
    base = N.NoiseModelParams(dot_model=1.0, exposure_model=1.0, bleed_reach_law=1.0, dot_sigma_px=1e-3,
                              exposure_bleed=10.0, exposure_oversize=10.0)
    on = base.replace(dot_bloom_common_radial_px=0.5, dot_bloom_common_x_px=0.3, dot_bloom_common_y_px=0.4)
    off = base.replace(dot_bloom_common_radial_px=0.0, dot_bloom_common_x_px=0.0, dot_bloom_common_y_px=0.0)
    sd = {}
    for name, params in (("on", on), ("off", off)):
        t = S.synthetic_table(params, [10.0], [intensity], [0.0], 1500, seed=3, pose_sigma_in=0.1, tilt_sigma_deg=2.0)
        t = t[t["detected"].astype(bool)]
        assert len(t) > 1400, len(t)
        mo = L.image_moments(params, L.batch_from_table(t))
        err = t[["est_x_m", "est_y_m", "est_z_m"]].to_numpy() - t[["true_x_m", "true_y_m", "true_z_m"]].to_numpy()
        if name == "on":  # (off, the errors are float32 round-off of the pose solve)
            z = (err - np.asarray(mo.mixture_mean())) / np.asarray(mo.predictive_sigma(params.outlier_scale))
            np.testing.assert_allclose(np.mean(z**2, axis=0), 1.0, atol=0.15)
        sd[name] = err.std(axis=0)
    assert np.all(sd["on"] > 5.0 * sd["off"]), sd
    w = N.dot_bloom_common_weight(on, jnp.log(jnp.asarray([0.95, 1.02, 1.15])))
    np.testing.assert_allclose(np.asarray(w), [0.0, 1.0, N.DOT_BLOOM_SECOND_GAIN], atol=0.01)


def test_blur_margin_raises_the_bleed_threshold_of_small_dot_images():
    """bloom_threshold_factor with the blur margin (``bleed_blur_px``): 1 at the reference scale
    for any margin, the plain reach law at margin 0, and for dots imaged at half the reference
    size (the 6 mm lens) a threshold higher than the plain law by the closed form
    ``(1 + lam/2 + b/B) (1 + lam) / ((1 + lam + b/B) (1 + lam/2))``."""
    lam = N.PAIR_REACH_RADII * N.DOT_RADIUS * N.SIZE_REF / N.BLOOM_PX_PER_FULLWELL
    half = jnp.log(0.5)
    for b in (0.0, 4.0):
        assert abs(float(N.bloom_threshold_factor(jnp.zeros(()), N.PAIR_REACH_RADII, b)) - 1.0) < 1e-6
    plain = float(N.bloom_threshold_factor(half, N.PAIR_REACH_RADII))
    assert abs(plain - (1.0 + lam / 2) / (1.0 + lam)) < 1e-6
    bb = 4.0 / N.BLOOM_PX_PER_FULLWELL
    blurred = float(N.bloom_threshold_factor(half, N.PAIR_REACH_RADII, 4.0))
    assert blurred > plain
    assert abs(blurred / plain - (1 + lam / 2 + bb) * (1 + lam) / ((1 + lam + bb) * (1 + lam / 2))) < 1e-6
    # The bleeding probability follows: at the plain law's threshold (p = 0.5) a half-size image
    # bleeds with the logistic of the threshold's log shift.
    params = N.NoiseModelParams(bleed_reach_law=1.0, exposure_bleed=1.3, exposure_bleed_width=0.02)
    log_e = jnp.log(1.3 * plain)
    _, p_plain = N.detection_probabilities(params, log_e, half, log_e, jnp.log(0.5))
    _, p_blur = N.detection_probabilities(params.replace(bleed_blur_px=4.0), log_e, half, log_e, jnp.log(0.5))
    want = 1.0 / (1.0 + math.exp(math.log(blurred / plain) / 0.02))
    assert abs(float(p_plain) - 0.5) < 1e-3 and abs(float(p_blur) - want) < 1e-3 and want < 0.4, (p_plain, p_blur)
