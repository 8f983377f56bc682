"""The operator as a human with errors (paper §6, §7).

Pure functions of :mod:`asal_batch.guidance.operator` and the supervisor are tested
directly (no compile); one approach-only run on the truss batch shape (shared compile)
checks that the overlay's pixel error reaches the stored estimates.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.episode import EpisodeConfig
from asal_batch.guidance import operator as O
from asal_batch.guidance import supervisor as S
from asal_batch.plants.capture_table import capture_margin
from asal_batch.sensing import camera as cam_model

IN = C.INCH
N = 20000


def _overlay_spread(px, range_in, seed=0):
    cfg = EpisodeConfig(operator_overlay_px=px).knobs()
    # On the optical axis, so the range error does not leak sideways (x / z * dz).
    true = jnp.broadcast_to(jnp.array([0.0, 0.0, range_in * IN]), (N, 3))
    got = O.overlay_camera(cfg, cam_model.intrinsics(), true, jax.random.PRNGKey(seed))
    return np.asarray(got - true).std(axis=0)


@pytest.mark.parametrize("range_in", [C.POSE_E_RANGE_IN, C.VAP_RANGE_IN])
def test_overlay_error_is_the_pixel_error_through_the_pinhole(range_in):
    """Seed 0, 20,000 draws: sideways sigma z / f, in range sigma z^2 / (f R), within 5 %."""
    px = 2.0
    f = C.focal_px(C.DEFAULT_LENS)
    z = range_in * IN
    sd = _overlay_spread(px, range_in)
    assert sd[0] == pytest.approx(px * z / f, rel=0.05)
    assert sd[1] == pytest.approx(px * z / f, rel=0.05)
    assert sd[2] == pytest.approx(px * z ** 2 / (f * O.PATTERN_RADIUS), rel=0.05)


def test_overlay_error_grows_with_range_and_vanishes_at_zero_px():
    near, far = _overlay_spread(2.0, C.POSE_E_RANGE_IN), _overlay_spread(2.0, C.VAP_RANGE_IN)
    assert np.all(far > 1.9 * near)  # lateral ~ z (2.1x), range ~ z^2 (4.4x)
    assert np.max(_overlay_spread(0.0, C.VAP_RANGE_IN)) < 1e-9


def test_confirmation_accepts_a_wrong_target_when_the_operator_misses_it():
    """One located target (the far-side one) at the VAP: caught iff the draw < catch."""
    have = jnp.array([True, False])
    wrong = jnp.array([True, False])
    for u0, catch, caught_want in ((0.5, 0.9, True), (0.95, 0.9, False), (0.95, 1.0, True), (0.0, 0.0, False)):
        cfg = EpisodeConfig(operator_confirm_catch=catch).knobs()
        params = SimpleNamespace(operator_u=jnp.full(8, u0))
        confirm, caught, kept = O.confirm_at_vap(cfg, params, jnp.asarray(True), jnp.asarray(True),
                                                 jnp.asarray(1), have, wrong)
        assert bool(confirm)
        assert bool(caught) == caught_want
        # Accepted, the wrong estimate stays and guides the grasp; caught, it is dropped.
        assert bool(kept[0]) == (not caught_want)


def _assist(residual_in, success, u=0.5, seed=0):
    """Right finger pair closing with no receptacle in its beam (2 in off in Z)."""
    cfg = EpisodeConfig(operator_assist_residual_in=residual_in, operator_assist_success=success).knobs()
    params = SimpleNamespace(operator_u=jnp.full(8, u))
    rel = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * IN]])
    closing = jnp.array([False, True])
    absent = closing & ~S.crossfire(cfg, rel)
    ok, assisted, residual = O.manual_assist(cfg, params, jnp.asarray(3), absent, jax.random.PRNGKey(seed))
    rel_eff = jnp.where(assisted[:, None], residual, rel)
    # The plant's close at that offset: the contact physics' zone (the MJX plant's table).
    seated = capture_margin(cfg.capture_radius, rel_eff) >= 0
    return S.verify_capture(cfg, closing, absent, ok, seated, rel_eff), residual


def test_assistance_leaves_a_residual_the_capture_zone_judges():
    (capture, missed, abort, _), _ = _assist(0.0, 1.0)
    assert bool(capture[1]) and not bool(missed[1]) and not bool(abort)
    # A residual far beyond the +/-0.25 in Y zone: the repositioned fingers miss.
    (capture, missed, abort, _), residual = _assist(5.0, 1.0)
    assert not bool(capture[1]) and bool(missed[1]) and not bool(abort)
    assert float(jnp.abs(residual[1]).max()) > 0.25 * IN
    # A failed repositioning is an abort.
    (capture, missed, abort, _), _ = _assist(0.0, 0.3, u=0.5)
    assert bool(abort) and not bool(capture[1])


def test_assist_residual_spread():
    """Seed-by-seed draws (400 keys): the residual's per-axis sigma is the key's value (+/-10 %)."""
    res = np.stack([np.asarray(_assist(0.1, 1.0, seed=s)[1]) for s in range(400)]) / IN
    assert res.std() == pytest.approx(0.1, rel=0.1)


def test_intervention_time_adds_a_response_wait_per_request():
    """20,000 keys: n requests take n (operator_time + mean wait), within 3 %; none take 0."""
    cfg = EpisodeConfig(operator_time=60.0, operator_response_time=10.0).knobs()
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    for n in range(O.MAX_REQUESTS + 1):
        t = np.asarray(jax.vmap(lambda k: O.intervention_time(cfg, k, jnp.asarray(n)))(keys))
        assert t.mean() == pytest.approx(n * 70.0, rel=0.03, abs=1e-6)
        assert np.all(t >= n * 60.0)
    off = EpisodeConfig(operator_response_time=0.0).knobs()
    assert float(O.intervention_time(off, keys[0], jnp.asarray(1))) == pytest.approx(60.0)


def test_operator_keys_are_validated():
    for key in ("operator_overlay_px", "operator_assist_residual_in", "operator_response_time"):
        with pytest.raises(ValueError, match=key):
            EpisodeConfig(**{key: -1.0})


def test_overlay_pixels_reach_the_stored_estimates(runner):
    """Fixed lighting (§7) makes the operator place most targets at pose E (seed 0, every
    install twice, approach only): a 10 px overlay spreads the stored range (X)
    estimates several times wider than a perfect one."""
    from asal_batch.runner import batch_functions

    installs = np.repeat(np.arange(102), 2).astype(np.int32)
    episodes = np.arange(204, dtype=np.int32)
    quiet = dict(lighting="fixed", robot_bias_sigma=0.0, robot_bias_rot_sigma_deg=0.0, robot_field_sigma=0.0)
    rms = {}
    for px in (0.0, 10.0):
        cfg = EpisodeConfig(operator_overlay_px=px, **quiet)
        params = runner.sample(cfg, installs, episodes, seed=0)
        ap = batch_functions()["approach"](runner.table, cfg.knobs(), runner.noise_params, params)
        assert int(np.asarray(ap.n_manual_id).sum()) > 100
        true = runner.table_np.groove[installs] + np.asarray(params.groove_offset)
        err = (np.asarray(ap.est) - true)[runner.table_np.has_rec[installs]] / IN
        rms[px] = np.sqrt(np.mean(err[:, 0] ** 2))
    # 10 px at 5.75 in: ~0.44 in in range, against ~0.05 in of the model's own error.
    assert rms[10.0] > 4 * rms[0.0]
    assert rms[10.0] > 0.3
