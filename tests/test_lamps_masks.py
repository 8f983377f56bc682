"""Lamps that fail (paper §6) and laminated masks knocked loose (paper §7).

* A failed lamp removes its share of the housing's light in both exposure models
  of the camera model and in the rendered path; with every lamp working the
  camera model is bit-identical to the model without lamps (default and
  calibrated parameters).
* ``lamp_failure_prob`` draws failed lamps per lamp and episode, on new keys (the
  other draws stay as they were); at 0.3 the manual identifications per episode
  rise far above the defaults' (issue 18's acceptance asks for 10x).
* ``target_mask = "laminated"`` misaligns a target's mask with
  ``mask_misalign_prob``, by a documented size distribution; the rolled-back
  mask never shifts; the removed ``mask_shift_sigma_in`` gets a clear error.

Each stochastic test states its seed and tolerance.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.episode import EpisodeConfig
from asal_batch.sensing import camera as cam
from asal_batch.study.config import load_study
from asal_batch.study.schema import StudyError
from asal_batch.vision.render import lamp_intensities, scale_lights

INCH = C.INCH
N_LAMPS = C.LIGHTS_PER_HOUSING
CALIBRATED = N.NoiseModelParams.load_json(
    os.path.join(os.path.dirname(__file__), "..", "studies", "noise_params_calibrated.json"))
EYE = jnp.eye(3)
ORIGIN = jnp.zeros(3)


def _targets(n: int, seed: int) -> N.TargetView:
    """n targets facing a camera at the origin, at ranges 5.75-12 in and up to 2 in off axis."""
    k_r, k_xy = jax.random.split(jax.random.PRNGKey(seed))
    z = jax.random.uniform(k_r, (n,), minval=C.POSE_E_RANGE_IN, maxval=C.VAP_RANGE_IN) * INCH
    xy = jax.random.uniform(k_xy, (n, 2), minval=-2.0, maxval=2.0) * INCH
    centre = jnp.concatenate([xy, z[:, None]], axis=1)
    return N.TargetView(centre=centre, u=jnp.tile(jnp.array([1.0, 0.0, 0.0]), (n, 1)),
                        v=jnp.tile(jnp.array([0.0, -1.0, 0.0]), (n, 1)),
                        normal=jnp.tile(jnp.array([0.0, 0.0, -1.0]), (n, 1)))


_observe_plain = jax.jit(jax.vmap(lambda p, k, t, i: N.observe(p, k, ORIGIN, EYE, t, i, cam.intrinsics("12mm")),
                                  in_axes=(None, 0, 0, 0)))
_observe_lamps = jax.jit(jax.vmap(lambda p, k, t, i, lamps: N.observe(p, k, ORIGIN, EYE, t, i,
                                                                      cam.intrinsics("12mm"), lamps=lamps),
                                  in_axes=(None, 0, 0, 0, None)))


# ---------------------------------------------------------------------------
# The camera model
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("params", [N.NoiseModelParams(), CALIBRATED], ids=["default", "calibrated"])
def test_every_lamp_working_is_bit_identical(params):
    """lamps = ones gives exactly the observations of lamps = None (400 images, seed 1, both models)."""
    n = 400
    targets = _targets(n, seed=1)
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    intensity = N.variable_intensity(jnp.linalg.norm(targets.centre, axis=-1))
    a = _observe_plain(params, keys, targets, intensity)
    b = _observe_lamps(params, keys, targets, intensity, jnp.ones(N_LAMPS))
    for name, x, y in zip(a._fields, a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


def test_failed_lamps_take_their_share_in_the_target_level_exposure():
    """exposure_model = 0: k failed lamps scale the exposure by exactly (5 - k) / 5; a dark housing is unlit."""
    p_cam = jnp.array([0.5, -0.3, 9.0]) * INCH
    base = float(N.log_exposure(N.NoiseModelParams(), p_cam, 0.6))
    for k in range(1, N_LAMPS + 1):
        lamps = jnp.ones(N_LAMPS).at[:k].set(0.0)
        got = float(N.log_exposure(N.NoiseModelParams(), p_cam, 0.6, lamps))
        if k < N_LAMPS:
            assert got - base == pytest.approx(math.log((N_LAMPS - k) / N_LAMPS), abs=1e-5)
        else:
            assert got < -50.0  # nothing lights it: the log of a tiny floor
    dark = N.detection_probabilities(N.NoiseModelParams(), jnp.asarray(got))[0]
    assert float(dark) < 1e-6


def test_failed_lamps_drop_their_spotlights_in_the_housing_exposure():
    """exposure_model = 1: each lamp's light is its own (the five single-lamp losses add up to the
    housing's light, leaving the room light), an off-axis target loses more to the lamp on its side,
    and the calibrated model leaves a target lit by the room light alone unidentified."""
    c = jnp.array([1.5, 0.0, 7.0]) * INCH  # off axis towards camera +x
    u, v = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, -1.0, 0.0])
    on, _ = N.dot_log_exposures(c, u, v, 1.0)
    off, _ = N.dot_log_exposures(c, u, v, 1.0, jnp.zeros(N_LAMPS))
    lost = np.zeros(5)
    drops = []
    for k in range(N_LAMPS):
        one, _ = N.dot_log_exposures(c, u, v, 1.0, jnp.ones(N_LAMPS).at[k].set(0.0))
        assert np.all(np.asarray(one) < np.asarray(on))
        lost += np.exp(np.asarray(on)) - np.exp(np.asarray(one))
        drops.append(float(jnp.mean(on - one)))
    np.testing.assert_allclose(lost, np.exp(np.asarray(on)) - np.exp(np.asarray(off)), rtol=1e-4)
    # Lamp 0 sits at camera -x (HOUSING_LIGHTS_CAM), far from the target: the least lost.
    assert N.HOUSING_LIGHTS_CAM[0, 0] < 0 and int(np.argmin(drops)) == 0
    expo = N.exposure_terms(CALIBRATED, c, u, v, 1.0, jnp.zeros(N_LAMPS))
    p_lit, _ = N.detection_probabilities(CALIBRATED, expo.lit)
    assert float(p_lit) < 0.05


def test_dark_housing_is_not_identified_at_any_range():
    """All five lamps failed: of 2,000 images (ranges 5.75-12 in, seed 3) the target-level model detects
    none (no light at all), the calibrated housing model at most 3 % (the room light alone gives exposure
    ~0.05 against its threshold 0.09: p_lit ~ 1 %); one lamp failed: over 99 % of those in view still are
    detected, at the variable intensity."""
    n = 2000
    targets = _targets(n, seed=3)
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    intensity = N.variable_intensity(jnp.linalg.norm(targets.centre, axis=-1))
    for params, lit_by_room in ((N.NoiseModelParams(), 0.0), (CALIBRATED, 0.03)):
        dark = _observe_lamps(params, keys, targets, intensity, jnp.zeros(N_LAMPS))
        assert float(jnp.mean(dark.detected)) <= lit_by_room
        one = _observe_lamps(params, keys, targets, intensity, jnp.ones(N_LAMPS).at[2].set(0.0))
        seen = np.asarray(one.in_view)
        assert seen.sum() > n / 2 and np.asarray(one.detected)[seen].mean() > 0.99


# ---------------------------------------------------------------------------
# The rendered path
# ---------------------------------------------------------------------------
def test_render_lights_follow_the_lamps():
    """scale_lights sets each housing lamp to the image's intensity times its output (a failed one dark)."""
    n = 2 * N_LAMPS + 1  # the ten housing lamps and one more light that must not change
    base = tuple(np.full((n, 3), v) for v in (0.2, 0.1, 0.05))
    model = SimpleNamespace(light_diffuse=np.zeros((n, 3)), light_specular=np.zeros((n, 3)),
                            light_ambient=np.zeros((n, 3)))
    lamps = np.ones((2, N_LAMPS))
    lamps[1, 3] = 0.0
    scale_lights(model, base, lamp_intensities(0.5, lamps), list(range(2 * N_LAMPS)))
    np.testing.assert_allclose(model.light_diffuse[:, 0], [0.1] * 8 + [0.0, 0.1, 0.0])
    np.testing.assert_allclose(model.light_specular[N_LAMPS + 3], 0.0)
    scale_lights(model, base, 0.25)  # one intensity for every light, as before
    np.testing.assert_allclose(model.light_diffuse, 0.05)


def test_rendered_dots_dim_as_the_model_says(install5_shooter):
    """Install 5 at 9 in, two lamps of each housing off: every dot's rendered radiance over the model's
    exposure with those lamps off is the model's reference radiance within 4 % (the render and the
    model number the lamps alike)."""
    import mujoco

    sh = install5_shooter
    m = sh.model
    lamps = np.ones((2, N_LAMPS))
    lamps[:, [0, 1]] = 0.0
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, f"light_{s}{k}") for s in "lr" for k in range(N_LAMPS)]
    f = C.focal_px("12mm")
    yy, xx = np.mgrid[0:C.IMAGE_HEIGHT_PX, 0:C.IMAGE_WIDTH_PX]
    ratios = []
    try:
        for side in sh.sides:
            sh.set_fabrication(side)
        sh.set_pose(sh.tool_pose(9.0))
        scale_lights(m, sh._light0, lamp_intensities(1.0, lamps), ids)
        for s, side in enumerate("lr"):
            if side not in sh.sides:
                continue
            rad = sh.radiance(side).mean(axis=2)
            fr = sh.target_frame(side)
            pos, rot = sh.camera(side)
            p_c, u_c, v_c = (fr["centre"] - pos) @ rot, fr["u"] @ rot, fr["v"] @ rot
            log_dots, _ = N.dot_log_exposures(jnp.asarray(p_c), jnp.asarray(u_c), jnp.asarray(v_c), 1.0,
                                              jnp.asarray(lamps[s]))
            for j, d in enumerate(sh.dots_camera(side)):
                x = f * d[0] / d[2] + (C.IMAGE_WIDTH_PX - 1) / 2
                y = f * d[1] / d[2] + (C.IMAGE_HEIGHT_PX - 1) / 2
                r_px = 0.5 * f * C.TARGET_DOT_DIAMETER_IN * INCH / d[2]
                disc = (xx - x) ** 2 + (yy - y) ** 2 < (0.6 * r_px) ** 2
                ratios.append(float(rad[disc].mean()) / math.exp(float(log_dots[j])))
    finally:
        sh.set_intensity(1.0)  # the session's shooter: leave every lamp as built
    ratios = np.array(ratios) / float(N.reference_radiance())
    assert ratios.size >= 5
    assert np.max(np.abs(ratios - 1.0)) < 0.04, ratios


# ---------------------------------------------------------------------------
# The episode draws
# ---------------------------------------------------------------------------
def _sample(runner, **changes):
    """Draws of 204 episodes (every install twice, seed 0: the truss_runs batch shape)."""
    inst = np.repeat(np.arange(102, dtype=np.int32), 2)
    params = runner.sample(EpisodeConfig(**changes), inst, np.arange(204, dtype=np.int32), 0)
    return jax.tree.map(np.asarray, params)


def _same_other_draws(a, b, skip):
    for name in a._fields:
        if name not in skip:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_lamp_draws(runner):
    """lamp_failure_prob 0: every lamp works; 0.3: 30 % of 2,040 lamps fail (+/-4 sigma), on new keys."""
    p0 = _sample(runner)
    p3 = _sample(runner, lamp_failure_prob=0.3)
    assert p0.lamps.shape == (204, 2, N_LAMPS) and np.all(p0.lamps == 1.0)
    rate = float((p3.lamps == 0.0).mean())
    assert abs(rate - 0.3) < 4 * math.sqrt(0.3 * 0.7 / p3.lamps.size), rate
    _same_other_draws(p0, p3, {"lamps"})


def test_mask_draws(runner):
    """Rolled: never shifted, whatever the probability. Laminated at 1: every present target shifted by
    0.5-1.5 x mask_misalign_in; at 0.2: 20 % of the targets (+/-4 sigma); other draws unchanged."""
    rolled = _sample(runner, mask_misalign_prob=1.0)
    assert not rolled.mask_misaligned.any() and np.all(rolled.mask_shift == 0.0)
    every = _sample(runner, target_mask="laminated", mask_misalign_prob=1.0)
    has = np.asarray(runner.table_np.has_rec)[every.install]
    np.testing.assert_array_equal(every.mask_misaligned, has)
    size = np.linalg.norm(every.mask_shift, axis=-1)[has] / INCH
    lo, hi = (1 - C.MASK_MISALIGN_SPREAD) * C.MASK_MISALIGN_IN, (1 + C.MASK_MISALIGN_SPREAD) * C.MASK_MISALIGN_IN
    assert size.min() >= lo - 1e-6 and size.max() <= hi + 1e-6 and size.std() > 0.05
    assert np.all(np.linalg.norm(every.mask_shift, axis=-1)[~has] == 0.0)
    # The shift reaches the target-level model's fabrication bias.
    np.testing.assert_allclose(every.fab_bias[..., :2] - rolled.fab_bias[..., :2], every.mask_shift, atol=1e-7)
    some = _sample(runner, target_mask="laminated", mask_misalign_prob=0.2)
    rate = float(some.mask_misaligned[has].mean())
    assert abs(rate - 0.2) < 4 * math.sqrt(0.2 * 0.8 / has.sum()), rate
    _same_other_draws(rolled, every, {"mask_shift", "mask_misaligned", "fab_bias", "fab_shape"})


# ---------------------------------------------------------------------------
# Study files
# ---------------------------------------------------------------------------
def _study(tmp_path, config: str, sweep: str = "") -> str:
    path = tmp_path / "s.toml"
    path.write_text('[study]\nname = "s"\nepisodes = 1\ninstalls = "1"\n\n[config]\n' + config + "\n" + sweep)
    return str(path)


def test_removed_mask_key_is_named_with_its_replacement(tmp_path):
    with pytest.raises(StudyError, match="mask_shift_sigma_in was removed.*target_mask"):
        load_study(_study(tmp_path, "mask_shift_sigma_in = 0.03"))
    sweep = '[sweep]\nmethod = "grid"\n[sweep.factors]\nmask_shift_sigma_in = [0.0, 0.03]\n'
    with pytest.raises(StudyError, match="mask_shift_sigma_in was removed"):
        load_study(_study(tmp_path, "", sweep))


@pytest.mark.parametrize("line, message", [
    ('target_mask = "lamnated"', r"target_mask = 'lamnated' is not allowed; choose one of \['rolled', 'laminated'\]"),
    ("lamp_failure_prob = 1.5", r"lamp_failure_prob = 1.5 is a probability in \[0, 1\]"),
    ("lamp_failure_prob = -0.1", r"lamp_failure_prob = -0.1 must be >= 0"),
    ('lamp_failure_prob = "high"', r"lamp_failure_prob = .high. must be a number"),
    ("mask_misalign_prob = 2.0", r"mask_misalign_prob = 2.0 is a probability"),
    ("mask_misalign_in = 1.5", r"mask_misalign_in = 1.5 must be at most 1.0 in"),
    ("lamp_failure_pro = 0.1", r"did you mean 'lamp_failure_prob'"),
])
def test_new_keys_are_validated(tmp_path, line, message):
    with pytest.raises(StudyError, match=message):
        load_study(_study(tmp_path, line))


# ---------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------
def test_failed_lamps_call_the_operator(truss_runs):
    """Every install twice (seed 0): lamp_failure_prob 0.3 fails about 3 of the 10 lamps per episode and
    raises the manual identifications per episode at least 10x over the defaults (the operator's overlay
    takes over where identification fails, paper §6)."""
    base = truss_runs()
    lamps = truss_runs(lamp_failure_prob=0.3)
    assert (base.lamps_failed == 0).all()
    assert abs(lamps.lamps_failed.mean() - 3.0) < 0.4
    manual0 = base.interventions_manual_id.sum()
    manual3 = lamps.interventions_manual_id.sum()
    assert manual3 >= 10 * max(manual0, 2), (manual0, manual3)
    # The identification failures follow the dark housings: episodes with an unidentified target
    # at pose E had more failed lamps than the others.
    had = lamps.interventions_manual_id > 0
    assert lamps.lamps_failed[had].mean() > lamps.lamps_failed[~had].mean() + 1.0


def test_variable_lights_are_set_for_the_cameras_distance_to_the_targets(runner):
    """Paper §7: the lights dim as the end-effector closes in, so that the targets
    are lit as at 12 in down to 5.75 in. The lamps ride with the cameras, so the
    exposure goes as intensity / (camera-to-target distance)^2, and the model's
    reference (intensity 1.0 at ``LIGHT_REF_RANGE``, 12 in) is exposure 1. Set for
    that distance (6.6 in at pose E) the schedule gives pose E exposure 1; set for
    the tool's range (5.75 in) it gave 0.76 (tolerance 2 %)."""
    from asal_batch import sensing
    from asal_batch.guidance import procedure as P
    from asal_batch.guidance.approach import lighting_range

    knobs = EpisodeConfig().knobs()
    rng = C.POSE_E_RANGE_IN
    for install in (0, 40, 80):
        row = jax.tree.map(lambda x: x[install], runner.table)
        st = P.approach_init(knobs, row)
        p = st.p_cmd + (C.VAP_RANGE_IN - rng) * C.INCH * st.r_base[:, 0]
        r_cmd = st.r_base @ P.pitch_up(P.aim(rng * C.INCH))
        cams = p + jnp.asarray(P.CAM_POS) @ r_cmd.T
        d = np.linalg.norm(np.asarray(row.target[:, 0] - cams), axis=-1)[np.asarray(row.has_rec)]
        light = float(sensing.variable_intensity(lighting_range(row, p, r_cmd)))
        exposure = light * (sensing.LIGHT_REF_RANGE / d) ** 2
        np.testing.assert_allclose(exposure, 1.0, atol=0.02, err_msg=f"install {install}")
