"""The C-engine plant (rollouts on every core) against its reference loop (mj_step in Python).

Same episodes, same model, same steps: the same outcomes, and the same plant
reports to rounding. The batch is the 16 installs of ``tests/test_episodes.py``
(every scenario), the same shape as its C-engine run, so the controller steps
that run compiled are reused here.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

from asal_batch.episode import EpisodeConfig
from asal_batch.plants import batch_model as bm
from asal_batch.plants import capture as cp
from asal_batch.plants import native as NV
from asal_batch.runner import NOISE_SENSOR, batch_functions, outcome_frame

#: The install rows of tests/test_episodes.py (installs 4 single, 1 direct, 8 greater, 5 less, ...).
ROWS = np.array([3, 0, 7, 4, 5, 9, 25, 60, 101, 2, 6, 13, 30, 45, 70, 90], np.int32)
CAPTURE_COLS = [f"capture_err_{a}_{s}_in" for s in "lr" for a in "xyz"]
#: Plant reports of the two paths may differ by the constraint solver's rounding
#: (the rollout starts each substep's solve from zero, the loop from the last step's).
REPORT_ATOL = 1e-9


def _batch(runner, episodes, cfg=None):
    cfg = cfg or EpisodeConfig()
    knobs = cfg.knobs()
    params = batch_functions()["sample"](runner.table, knobs, 0, 0, ROWS, episodes)
    ap = NOISE_SENSOR.approach(runner, cfg, params, 0, 0)
    fields = bm.episode_fields(runner.table_np, ROWS, np.asarray(params.groove_offset),
                               np.asarray(params.ee_roll_stiffness))
    return cfg, params, ap, fields


@pytest.fixture(scope="module")
def runs(runner):
    """The same 16 episodes through both plants, with their per-slot traces."""
    cfg, params, ap, fields = _batch(runner, np.arange(len(ROWS), dtype=np.int32))
    out = {}
    for name, plant in (("native", NV.run_grasp_native), ("loop", NV.run_grasp_native_loop)):
        trace = []
        gs = plant(cfg.knobs(), runner.table, params, ap, fields, geometry=cfg.capture_geometry(), trace=trace)
        out[name] = {"gs": gs, "trace": trace, "df": outcome_frame(runner.table_np, params, ap, gs, 0, 0)}
    out["inputs"] = (cfg, params, ap, fields)
    return out


def test_same_outcomes_as_the_reference_loop(runs):
    a, b = runs["native"]["df"], runs["loop"]["df"]
    assert set(a.scenario) == {"single", "direct", "greater", "less"}
    assert (a.failure.values == b.failure.values).all()
    assert (a.success.values == b.success.values).all()
    np.testing.assert_array_equal(np.asarray(runs["native"]["gs"].captured), np.asarray(runs["loop"]["gs"].captured))
    for c in a.columns:
        if a[c].dtype.kind == "f":
            np.testing.assert_allclose(a[c].values, b[c].values, rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=c)


def test_same_plant_reports_for_every_episode_still_running(runs):
    _, _, ap, _ = runs["inputs"]
    done = np.asarray(ap.mode) != 2  # a failed approach is done before the first slot
    for slot, (tn, tl) in enumerate(zip(runs["native"]["trace"], runs["loop"]["trace"])):
        run = ~done
        for key in ("xmat_ee", "site_xpos", "xmat_rec", "sensordata"):
            np.testing.assert_allclose(tn["obs"][key][run], tl["obs"][key][run], rtol=0, atol=REPORT_ATOL,
                                       err_msg=f"slot {slot} {key}")
        np.testing.assert_array_equal(tn["obs"]["seated"], tl["obs"]["seated"])
        done = np.asarray(tl["gs"].done)


def test_controller_compiles_once_per_batch_shape(runner, runs):
    cfg, params, ap, fields = runs["inputs"]
    # The grasp state the first slot starts from has the types of the state a slot
    # returns (weak types included), so every slot calls the same compiled functions.
    start = NV._native_start(*NV._one_device(cfg.knobs(), runner.table, params, ap))[1]
    aval = lambda t: [jax.api_util.shaped_abstractify(x) for x in jax.tree.leaves(t)]  # noqa: E731
    assert [(a.shape, a.dtype, a.weak_type) for a in aval(start)] == \
        [(a.shape, a.dtype, a.weak_type) for a in aval(runs["native"]["gs"])]
    before = NV.controller_cache_sizes()
    cfg2, params2, ap2, fields2 = _batch(runner, np.arange(len(ROWS), 2 * len(ROWS), dtype=np.int32))
    NV.run_grasp_native(cfg2.knobs(), runner.table, params2, ap2, fields2, geometry=cfg2.capture_geometry())
    assert NV.controller_cache_sizes() == before


def _offsets():
    """Offsets [in] along every axis out to 1.5 in (prong tips met during the approach
    included) and spread over the capture zone's box and beyond."""
    sweep, _ = cp.sweep_offsets()
    rng = np.random.default_rng(7)
    return np.concatenate([sweep[::5], rng.uniform(-1.0, 1.0, (40, 3)) * [0.8, 0.4, 1.2]])


def test_close_from_first_contact_is_the_full_close():
    offs = _offsets()
    full = cp.close_fingers(offs)
    fast = cp.close_fingers(offs, from_first_contact=True)
    assert 0 < full.captured.sum() < len(offs)
    np.testing.assert_array_equal(fast.captured, full.captured)
    # Rounding (the shifted shared start) that sliding contacts carry on: up to 3e-8 m
    # seen, against the capture tolerances of 1.3 mm (capture.SEAT_TOL_IN, GAP_TOL_IN).
    np.testing.assert_allclose(fast.groove_offset, full.groove_offset, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.finger_gap, full.finger_gap, rtol=0, atol=1e-6)


def test_contact_free_prefix_has_no_contact():
    """Every step :func:`free_prefix_steps` skips is contact-free in the full rollout."""
    g = cp.CaptureGeometry()
    m = cp.capture_model(g)
    offs = _offsets()[::3] * cp.IN
    skip = cp.free_prefix_steps(offs, g)
    ctrl, qpos0 = cp._schedule(offs, g)
    d = mujoco.MjData(m)
    first = []
    for i in range(len(offs)):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos0[i]
        t = 0
        while t < cp.NSTEP:
            d.ctrl[:] = ctrl[i, t]
            mujoco.mj_step(m, d)
            if d.ncon:
                break
            t += 1
        first.append(t)
    first = np.array(first)
    assert (skip <= first).all(), (skip, first)
    # Not vacuous: it skips most of the approach wherever nothing touches early.
    assert np.median(skip) > cp.APPROACH_STEPS
