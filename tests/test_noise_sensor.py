"""Tests of the camera model and the statistical pose-estimation (noise) sensor.

Paper claims checked: translation within +/-0.25 in at the VAP (§3), the 12 mm
lens more accurate than the 6 mm one (§3), fixed lighting bleeding at close
range and variable lighting fixing it (§7), angles "almost random" (§3), the
wrong-target hazard of the identification (§7). Each test states its seed and
tolerance; the sample sizes make a genuine regression fail by many sigma.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.sensing import camera as cam
from asal_batch import sensing as N

INCH = C.INCH
PARAMS = N.NoiseModelParams()
EYE = jnp.eye(3)
ORIGIN = jnp.zeros(3)
#: Paper §3: translations "consistently falling within +/-0.25 in along all three axes".
PAPER_TRANSLATION_BOUND_IN = 0.25
#: Brief/§7 reading: with one fixed light level the bleeding failures lie below 8 in.
BLEED_ONSET_IN = 8.0


def facing_target(x_in: float = 0.0, y_in: float = 0.0, z_in: float = C.VAP_RANGE_IN) -> N.TargetView:
    """Target squarely facing a camera at the origin looking along world +z."""
    return N.TargetView(
        centre=jnp.array([x_in, y_in, z_in]) * INCH,
        u=jnp.array([1.0, 0.0, 0.0]),
        v=jnp.array([0.0, -1.0, 0.0]),
        normal=jnp.array([0.0, 0.0, -1.0]),
    )


# One compiled batch function per argument layout, shared by the tests.
_observe_keys = jax.jit(jax.vmap(N.observe, in_axes=(None, 0, None, None, None, None, None)))
_observe_targets = jax.jit(jax.vmap(N.observe, in_axes=(None, 0, None, None, 0, 0, None)))
_observe_one = jax.jit(N.observe)


def draws(n: int, seed: int, target: N.TargetView, intensity=1.0, lens: str = "12mm"):
    """n observations of one target from the origin camera with keys from seed."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return _observe_keys(PARAMS, keys, ORIGIN, EYE, target, jnp.float32(intensity), cam.intrinsics(lens))


def errors_in(obs) -> np.ndarray:
    """Translation errors (estimate - truth) in inches, shape (n, 3)."""
    return np.asarray(obs.position - obs.true_position) / INCH


# ---------------------------------------------------------------------------
# Camera geometry
# ---------------------------------------------------------------------------
def test_optical_axis_projects_to_principal_point():
    intr = cam.intrinsics("12mm")
    px = np.asarray(cam.project(jnp.array([[0.0, 0.0, 0.3], [0.0, 0.0, 2.0]]), intr))
    np.testing.assert_allclose(px, [[intr.cx, intr.cy]] * 2, atol=1e-4)
    assert intr.cx == pytest.approx((C.IMAGE_WIDTH_PX - 1) / 2)
    assert intr.cy == pytest.approx((C.IMAGE_HEIGHT_PX - 1) / 2)


@pytest.mark.parametrize("lens", sorted(C.LENS_FOCAL_MM))
def test_fovy_matches_constants(lens):
    _, fovy = cam.field_of_view_deg(cam.intrinsics(lens))
    assert fovy == pytest.approx(C.fovy_deg(lens), abs=1e-9)


def test_world_camera_round_trip_and_mujoco_convention():
    # A camera at (1, 2, 3) looking along world +x, image right = world -y.
    rot = jnp.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pos = jnp.array([1.0, 2.0, 3.0])
    p = jnp.array([1.5, 2.0, 3.0])
    pc = cam.world_to_camera(p, pos, rot)
    np.testing.assert_allclose(np.asarray(pc), [0.0, 0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(np.asarray(cam.camera_to_world(pc, pos, rot)), np.asarray(p), atol=1e-6)
    # The same camera written as MuJoCo would: x right, y up, looking along -z.
    mj = rot * jnp.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(np.asarray(cam.rotation_from_mujoco(mj.reshape(9))), np.asarray(rot))


# ---------------------------------------------------------------------------
# Field of view
# ---------------------------------------------------------------------------
def test_field_of_view():
    intr12, intr6 = cam.intrinsics("12mm"), cam.intrinsics("6mm")
    key = jax.random.PRNGKey(0)
    ahead = _observe_one(PARAMS, key, ORIGIN, EYE, facing_target(), 1.0, intr12)
    assert bool(ahead.in_view)
    # Half the horizontal field at 12 in is 12 * 4.4 / 12 = 4.4 in (12 mm lens).
    half12 = C.VAP_RANGE_IN * C.CCD_WIDTH_MM / 2 / C.LENS_FOCAL_MM["12mm"]
    aside = facing_target(x_in=half12 + 0.5)
    assert not bool(_observe_one(PARAMS, key, ORIGIN, EYE, aside, 1.0, intr12).in_view)
    assert bool(_observe_one(PARAMS, key, ORIGIN, EYE, aside, 1.0, intr6).in_view)
    # Largest sideways offset still in view, scanned on a 0.05 in grid.
    offsets = jnp.arange(0.0, 12.0, 0.05)
    targets = jax.vmap(lambda x: facing_target(x_in=x))(offsets)
    keys = jax.random.split(key, offsets.shape[0])
    ints = jnp.ones(offsets.shape[0])
    reach = {}
    for lens in ("12mm", "6mm"):
        vis = np.asarray(_observe_targets(PARAMS, keys, ORIGIN, EYE, targets, ints, cam.intrinsics(lens)).in_view)
        reach[lens] = float(offsets[vis].max())
    assert reach["6mm"] > reach["12mm"] + 3.0
    # The pattern's half-width (0.7 in) plus the dot keeps the centre inside the half-field.
    assert half12 - 1.2 < reach["12mm"] < half12
    # Behind the camera and facing away are not in view.
    behind = facing_target(z_in=-C.VAP_RANGE_IN)
    assert not bool(_observe_one(PARAMS, key, ORIGIN, EYE, behind, 1.0, intr12).in_view)
    away = facing_target()._replace(normal=jnp.array([0.0, 0.0, 1.0]), v=jnp.array([0.0, 1.0, 0.0]))
    assert not bool(_observe_one(PARAMS, key, ORIGIN, EYE, away, 1.0, intr12).in_view)


# ---------------------------------------------------------------------------
# Translation accuracy (paper §3)
# ---------------------------------------------------------------------------
def test_translation_within_quarter_inch_at_vap():
    obs = draws(20000, seed=0, target=facing_target(), lens="12mm")
    err = errors_in(obs)
    frac = (np.abs(err) <= PAPER_TRANSLATION_BOUND_IN).mean(axis=0)
    assert np.all(frac >= 0.997), frac
    # Unbiased with no fabrication error and a face-on target (shadows cancel).
    assert np.all(np.abs(err.mean(axis=0)) < 0.005)


def test_spread_grows_with_range_and_focal_length():
    near = errors_in(draws(20000, seed=1, target=facing_target(z_in=C.POSE_E_RANGE_IN)))
    far = errors_in(draws(20000, seed=2, target=facing_target(z_in=C.VAP_RANGE_IN)))
    wide = errors_in(draws(20000, seed=3, target=facing_target(z_in=C.VAP_RANGE_IN), lens="6mm"))
    s_near, s_far, s_wide = near.std(axis=0), far.std(axis=0), wide.std(axis=0)
    ratio = C.VAP_RANGE_IN / C.POSE_E_RANGE_IN
    # Lateral ~ r, range ~ r^2 (5 % tolerance on 20000 draws: ~1 % std error).
    np.testing.assert_allclose(s_far[:2] / s_near[:2], ratio, rtol=0.05)
    assert s_far[2] / s_near[2] == pytest.approx(ratio**2, rel=0.05)
    # Half the focal length doubles every spread.
    np.testing.assert_allclose(s_wide / s_far, 2.0, rtol=0.05)
    within_wide = (np.abs(wide) <= PAPER_TRANSLATION_BOUND_IN).mean(axis=0)
    assert within_wide[2] < 0.95


def test_fabrication_and_shadow_bias():
    intr = cam.intrinsics("12mm")
    key = jax.random.PRNGKey(4)
    quiet = PARAMS.replace(pixel_sigma_px=0.0, pixel_sigma_range_px=0.0)
    tgt = facing_target()
    fab = jnp.array([0.05, -0.02, 0.01]) * INCH
    o = _observe_one(quiet, key, ORIGIN, EYE, tgt, 1.0, intr, fab_bias=fab, shadow_scale=0.0)
    # u = +x, v = -y, normal = -z in the camera frame.
    np.testing.assert_allclose(np.asarray(o.position - o.true_position) / INCH, [0.05, 0.02, -0.01], atol=1e-5)
    # Off-axis target: the centroid moves away from the lights (the camera), in
    # the target plane, growing with the incidence angle.
    shifts = []
    for x_in in (1.0, 3.0):
        t = facing_target(x_in=x_in)
        o = _observe_one(quiet, key, ORIGIN, EYE, t, 1.0, intr)
        d = np.asarray(o.position - o.true_position)
        assert d[0] > 0 and abs(d[1]) < 1e-9 and abs(d[2]) < 1e-9
        expected = quiet.shadow_gain * x_in / C.VAP_RANGE_IN
        assert d[0] == pytest.approx(expected, rel=1e-3)
        shifts.append(d[0])
    assert shifts[1] > 2.5 * shifts[0]


# ---------------------------------------------------------------------------
# Lighting (paper §7)
# ---------------------------------------------------------------------------
def test_fixed_intensity_bleeds_at_close_range():
    at12 = draws(20000, seed=5, target=facing_target(z_in=C.VAP_RANGE_IN), intensity=1.0)
    at_e = draws(20000, seed=6, target=facing_target(z_in=C.POSE_E_RANGE_IN), intensity=1.0)
    assert float(at12.detected.mean()) > 0.99
    assert float(at_e.detected.mean()) < 0.2
    assert bool(jnp.all(at_e.in_view))  # the failures are bleeding, not the field of view
    # Ranges uniform in [5.75, 12] in: failures concentrate below 8 in.
    n = 20000
    k_r, k_obs = jax.random.split(jax.random.PRNGKey(7))
    r_in = jax.random.uniform(k_r, (n,), minval=C.POSE_E_RANGE_IN, maxval=C.VAP_RANGE_IN)
    targets = jax.vmap(lambda z: facing_target(z_in=z))(r_in)
    obs = _observe_targets(PARAMS, jax.random.split(k_obs, n), ORIGIN, EYE, targets, jnp.ones(n), cam.intrinsics("12mm"))
    fail = ~np.asarray(obs.detected)
    r_in = np.asarray(r_in)
    assert fail.sum() > 1000
    assert (r_in[fail] < BLEED_ONSET_IN).mean() >= 0.90
    assert np.all(np.asarray(obs.bled)[fail] | ~np.asarray(obs.lit)[fail])


def test_variable_intensity_never_bleeds():
    grid = np.linspace(C.VAP_RANGE_IN, C.POSE_E_RANGE_IN, 14)
    n = 4000
    targets = jax.vmap(lambda z: facing_target(z_in=z))(jnp.repeat(jnp.asarray(grid), n))
    intensity = N.variable_intensity(jnp.repeat(jnp.asarray(grid), n) * INCH)
    keys = jax.random.split(jax.random.PRNGKey(8), grid.size * n)
    obs = _observe_targets(PARAMS, keys, ORIGIN, EYE, targets, intensity, cam.intrinsics("12mm"))
    rate = np.asarray(obs.detected).reshape(grid.size, n).mean(axis=1)
    assert np.all(rate > 0.999), dict(zip(grid.round(2), rate))
    np.testing.assert_allclose(np.asarray(obs.exposure), 1.0, rtol=1e-4)
    assert float(N.variable_intensity(C.VAP_RANGE_IN * INCH)) == pytest.approx(1.0)
    assert float(N.variable_intensity(2 * C.VAP_RANGE_IN * INCH)) == pytest.approx(1.0)


def test_off_axis_falloff_underlights_the_wide_lens_edge():
    # Near the edge of the 6 mm lens's field at 12 in the beam has fallen off.
    half6 = C.VAP_RANGE_IN * C.CCD_WIDTH_MM / 2 / C.LENS_FOCAL_MM["6mm"]
    obs = draws(4000, seed=9, target=facing_target(x_in=half6 - 1.5), lens="6mm")
    assert bool(jnp.all(obs.in_view))
    assert float(obs.lit.mean()) < 0.5


# ---------------------------------------------------------------------------
# Angles (paper §3, figs. 13-15)
# ---------------------------------------------------------------------------
def test_angles_almost_random():
    # A target pitched 10 deg and yawed 5 deg: the flip and the noise are both visible.
    a, b = math.radians(10.0), math.radians(5.0)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rot = rx @ ry
    base = facing_target()
    tgt = N.TargetView(base.centre, jnp.asarray(rot @ np.asarray(base.u)), jnp.asarray(rot @ np.asarray(base.v)),
                       jnp.asarray(rot @ np.asarray(base.normal)))
    obs = draws(20000, seed=10, target=tgt)
    err = np.asarray(obs.angles - obs.true_angles)
    err = np.degrees(np.arctan2(np.sin(err), np.cos(err)))
    big = (np.abs(err) > 5.0).mean(axis=0)
    assert big[1] > 0.5 and big[2] > 0.5, big
    np.testing.assert_allclose(np.degrees(np.asarray(obs.true_angles[0]))[1], 10.0, atol=0.5)


# ---------------------------------------------------------------------------
# Identification among candidates (paper §7)
# ---------------------------------------------------------------------------
def _candidates(x0_in: float, x1_in: float) -> N.TargetView:
    a, b = facing_target(x_in=x0_in), facing_target(x_in=x1_in)
    return jax.tree_util.tree_map(lambda p, q: jnp.stack([p, q]), a, b)


_select = jax.jit(jax.vmap(N.select_target, in_axes=(None, 0, None, None, None, None, None, None, None)))


def _select_many(cands, pattern_ok, ee_mid, seed, n=256):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return _select(PARAMS, keys, ORIGIN, EYE, cands, jnp.asarray(pattern_ok), jnp.float32(1.0),
                   cam.intrinsics("12mm"), ee_mid)


def test_select_wrong_target_when_correct_one_out_of_view():
    # Candidate 0 is the correct one (on the end-effector midpoint's side) but out
    # of the 12 mm field; candidate 1, on the opposite side of the node, is visible.
    sel = _select_many(_candidates(6.0, 0.0), [True, True], jnp.array([40.0, 0.0, 12.0]) * INCH, seed=11)
    assert float(sel.found.mean()) > 0.99
    assert np.all(np.asarray(sel.index)[np.asarray(sel.found)] == 1)
    assert np.all(np.asarray(sel.n_found) <= 1)


def test_select_closest_to_midpoint_when_both_visible():
    sel = _select_many(_candidates(-1.5, 1.5), [True, True], jnp.array([40.0, 0.0, 12.0]) * INCH, seed=12)
    index, n_found = np.asarray(sel.index), np.asarray(sel.n_found)
    assert (index == 1).mean() > 0.99
    assert (n_found == 2).mean() > 0.99
    assert np.all(np.asarray(sel.obs.detected) == np.asarray(sel.found))
    # Seen from the other side the other one is chosen.
    sel = _select_many(_candidates(-1.5, 1.5), [True, True], jnp.array([-40.0, 0.0, 12.0]) * INCH, seed=13)
    assert (np.asarray(sel.index) == 0).mean() > 0.99
    # The keyed pattern rejects the wrongly oriented one: only the other is found.
    sel = _select_many(_candidates(-1.5, 1.5), [True, False], jnp.array([40.0, 0.0, 12.0]) * INCH, seed=14)
    assert (np.asarray(sel.index) == 0).mean() > 0.99
    assert np.all(np.asarray(sel.n_found) <= 1) and (np.asarray(sel.n_detected) == 2).mean() > 0.99


def test_select_none_found():
    sel = _select_many(_candidates(-9.0, 9.0), [True, True], jnp.zeros(3), seed=15, n=16)
    assert not np.any(np.asarray(sel.found))
    assert np.all(np.asarray(sel.index) == -1)
    assert np.all(np.asarray(sel.n_found) == 0)
    assert not np.any(np.asarray(sel.obs.detected))
    assert np.asarray(sel.index).dtype == np.int32


# ---------------------------------------------------------------------------
# Determinism, batching, NaN safety
# ---------------------------------------------------------------------------
def test_same_key_same_output_different_key_different():
    intr = cam.intrinsics("12mm")
    tgt = facing_target(x_in=1.0)
    a = _observe_one(PARAMS, jax.random.PRNGKey(16), ORIGIN, EYE, tgt, 1.0, intr)
    b = _observe_one(PARAMS, jax.random.PRNGKey(16), ORIGIN, EYE, tgt, 1.0, intr)
    c = _observe_one(PARAMS, jax.random.PRNGKey(17), ORIGIN, EYE, tgt, 1.0, intr)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.allclose(np.asarray(a.position), np.asarray(c.position))
    assert not np.allclose(np.asarray(a.angles), np.asarray(c.angles))


def test_jit_vmap_batch_has_no_nan():
    n = 64
    k_pos, k_rot, k_obs, k_int = jax.random.split(jax.random.PRNGKey(18), 4)
    # Random camera positions around a face-on target, random camera attitudes
    # (some looking away, some with the target behind): all outputs stay finite.
    cam_pos = jax.random.normal(k_pos, (n, 3)) * 0.2
    q, _ = jnp.linalg.qr(jax.random.normal(k_rot, (n, 3, 3)))
    cam_rot = q * jnp.sign(jnp.linalg.det(q))[:, None, None]
    cam_rot = cam_rot.at[: n // 2].set(jnp.eye(3))
    intensity = jax.random.uniform(k_int, (n,))
    f = jax.jit(jax.vmap(N.observe, in_axes=(None, 0, 0, 0, None, 0, None)))
    obs = f(PARAMS, jax.random.split(k_obs, n), cam_pos, cam_rot, facing_target(), intensity, cam.intrinsics("6mm"))
    for name, leaf in obs._asdict().items():
        assert leaf.shape[0] == n, name
        assert np.all(np.isfinite(np.asarray(leaf, dtype=np.float64))), name
    assert obs.position.shape == (n, 3) and obs.angles.shape == (n, 3)
    assert 0 < int(obs.in_view.sum()) < n
    # Gradients of the detection probabilities (for likelihood fitting) are finite too.
    g = jax.grad(lambda p: jnp.sum(f(p, jax.random.split(k_obs, n), cam_pos, cam_rot, facing_target(), intensity,
                                      cam.intrinsics("6mm")).p_lit))(PARAMS)
    assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(g))


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------
def test_params_pytree_and_json_round_trip(tmp_path):
    leaves = jax.tree_util.tree_leaves(PARAMS)
    assert len(leaves) == len(N.NoiseModelParams.field_names())
    assert all(isinstance(x, float) for x in leaves)
    changed = PARAMS.replace(pixel_sigma_px=0.4, exposure_bleed=3.0)
    path = tmp_path / "noise.json"
    changed.save_json(path)
    loaded = N.NoiseModelParams.load_json(path)
    assert loaded == changed
    assert N.NoiseModelParams.from_dict({}) == PARAMS
    with pytest.raises(ValueError, match="pixel_sigma"):
        N.NoiseModelParams.from_dict({"pixel_sigma": 0.3})
    with pytest.raises(ValueError, match="flip_prob"):
        N.NoiseModelParams.from_dict({"flip_prob": "often"})
    # A batch of parameter sets vmaps like any pytree.
    batch = jax.tree_util.tree_map(lambda x: jnp.full((3,), x), PARAMS)
    out = jax.jit(jax.vmap(N.observe, in_axes=(0, None, None, None, None, None, None)))(
        batch, jax.random.PRNGKey(19), ORIGIN, EYE, facing_target(), 1.0, cam.intrinsics("12mm"))
    assert out.position.shape == (3, 3)
