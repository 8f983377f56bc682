"""Calibration of the statistical camera model (asal_batch.vision.validation: likelihood,
parameters, fit) and the validation report (acceptance, run).

* The likelihood's per-image moments agree with Monte-Carlo draws of the sensor
  itself (sensing.observe with fabrication shape terms): the calibration fits the
  model the batch runs draw from.
* On a synthetic grid drawn from the model with known parameters, the fit from
  the default parameters recovers them (seed 0; tolerances stated per
  parameter, each 1.5-4x the largest error seen over seeds 0-4: the range
  exponents are the least identified, up to 0.4 off, because fabrication
  noise dominates the range spread wherever dots are offset, and the
  bleeding threshold trades against its image-scale exponent; the quadratic
  residual range gain shares its data with the linear one and is recovered
  to within about 3 of 5).
* The quadratic residual range term (``fab_residual_range_quad_gain``) only
  rescales the estimate along its ray: detection and the other draws are
  unchanged.
* On a tiny rendered grid (3 poses x 3 ranges x 2 cameras, 640 x 480), the
  calibration runs and lowers the likelihood, and the report writes every file.
* The spread stage: its loss is the per-cell spread mismatch the report
  shows; on a synthetic grid whose errors carry a tail the model cannot
  represent (4 % of the poses with 15x noise, seed 5) it at least halves the
  mismatch the likelihood leaves while keeping 90 % of its gain, and the
  cross-validation over ranges prefers it to the likelihood alone.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.vision.validation import acceptance as A
from asal_batch.vision.validation import criteria as CR
from asal_batch.vision.validation import fit as FT
from asal_batch.vision.validation import grid as G
from asal_batch.vision.validation import likelihood as L
from asal_batch.vision.validation import parameters as PR
from asal_batch.vision.validation import synthetic as S

SEED = 0
#: "True" parameters of the synthetic grid: of the size the renders show.
TRUE = N.NoiseModelParams(
    pixel_sigma_px=0.05, pixel_sigma_range_px=0.08, pixel_sigma_range_exponent=1.0, fab_scale_gain=1.0,
    fab_aniso_gain=0.5, fab_fit_limit_px=2.5, fab_fit_width=0.2, fab_noise_lateral_gain=0.2,
    fab_noise_range_gain=0.25, fab_residual_range_gain=0.1, exposure_bleed=3.0, exposure_bleed_width=0.15,
    exposure_bleed_size_exponent=0.2, exposure_min=0.25, exposure_min_width=0.15,
    fab_residual_range_quad_gain=5.0)
#: Relative (rel) or absolute (abs) recovery tolerance per parameter. Fitted
#: but not checked, because their start values (FIT_START or the defaults)
#: already lie within any tolerance that the fit's own scatter allows:
#: pixel_sigma_exponent, fab_scale_gain, fab_residual_range_gain,
#: fab_residual_range_quad_gain, exposure_bleed_size_exponent.
TOLERANCES = {
    "pixel_sigma_px": ("rel", 0.20),
    "pixel_sigma_range_px": ("rel", 0.30),
    "pixel_sigma_range_exponent": ("abs", 0.60),
    "fab_aniso_gain": ("abs", 0.15),
    "fab_noise_lateral_gain": ("rel", 0.20),
    "fab_noise_range_gain": ("rel", 0.20),
    "fab_fit_limit_px": ("rel", 0.15),
    "exposure_bleed": ("rel", 0.12),
    "exposure_min": ("rel", 0.30),
}


@pytest.fixture(scope="module")
def synthetic():
    """1080 images: 4 ranges x 3 intensities x 3 dot sigmas x 30, drawn from TRUE."""
    return S.synthetic_table(TRUE, [12.0, 9.0, 7.0, 5.75], [0.3, 1.0, 2.5], [0.0, 0.01, 0.03], 30, seed=SEED)


def test_fabrication_terms_of_known_patterns():
    c = N.DOT_UV - N.DOT_UV.mean(axis=0)
    bias, shape = N.fabrication_terms(jnp.asarray(0.02 * c), jnp.asarray([1e-3, -2e-3]))
    np.testing.assert_allclose(np.asarray(bias), [1e-3, -2e-3, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(shape), [0.02, 0.0, 0.0], atol=1e-6)
    # Stretch along u only: s_u = 0.02, s_v = 0, so a = 0.01; no similarity explains it all.
    _, shape = N.fabrication_terms(jnp.asarray(0.02 * c * np.array([1.0, 0.0])))
    assert abs(float(shape[1]) - 0.01) < 1e-6 and 0.0 < float(shape[0]) < 0.02 and float(shape[2]) > 0.0
    # A rigid shift has no shape; a batch of targets broadcasts.
    _, shape = N.fabrication_terms(jnp.ones((3, 5, 2)) * 1e-3)
    assert shape.shape == (3, 3) and float(jnp.abs(shape).max()) < 1e-6


def test_moments_match_the_sensor():
    """Mean and std of 4000 observe() draws vs the likelihood's moments, one image."""
    params = TRUE.replace(fab_gain=1.0)
    rng = np.random.default_rng(SEED)
    offs = jnp.asarray(rng.normal(0, 0.02 * C.INCH, (5, 2)), jnp.float32)
    fb, fs = N.fabrication_terms(offs)
    n_c = jnp.asarray([0.05, -0.1, -1.0]) / jnp.linalg.norm(jnp.asarray([0.05, -0.1, -1.0]))
    u_c = jnp.asarray([1.0, 0.0, 0.0]) - n_c[0] * n_c
    u_c = u_c / jnp.linalg.norm(u_c)
    tgt = N.TargetView(jnp.asarray([0.4, -0.3, 10.0]) * C.INCH, u_c, jnp.cross(n_c, u_c), n_c)
    intr = N.intrinsics("12mm")
    keys = jax.random.split(jax.random.PRNGKey(SEED), 4000)
    obs = jax.jit(jax.vmap(N.observe, in_axes=(None, 0, None, None, None, None, None, None, None, None)))(
        params, keys, jnp.zeros(3), jnp.eye(3), tgt, 1.0, intr, fb, 0.0, fs)
    det = np.asarray(obs.detected)
    err = np.asarray(obs.position - obs.true_position)[det]
    batch = L.ImageBatch(p=tgt.centre[None], u=tgt.u[None], v=tgt.v[None], n=tgt.normal[None],
                         intensity=jnp.ones(1), intr=jax.tree.map(lambda x: jnp.asarray([x], jnp.float32), intr),
                         fab_bias=fb[None], fab_shape=fs[None],
                         # Dot-level geometry: unused by the target-level model (dot_model = 0).
                         dot_position=tgt.centre[None], dot_gain=jnp.zeros((1, 3, 2)), dot_rms=jnp.zeros(1),
                         dot_alt=tgt.centre[None], dot_gap=jnp.ones(1), dot_gap_gain=jnp.zeros(1),
                         shadow_scale=jnp.zeros(1),
                         detected=jnp.ones(1), err=jnp.zeros((1, 3)),
                         dot_offset_gain=jnp.zeros((1, 3)), dot_alt_offset_gain=jnp.zeros((1, 3)),
                         dot_scale_gain=jnp.zeros((1, 3)), dot_shift_gain=jnp.zeros((1, 3, 2)))
    mo = L.image_moments(params, batch)
    sd = np.asarray(mo.sigma[0])
    # Sampling: 4000 draws give the mean to sd/63 and the std to ~1.1 %; 5 sigma / 5 %.
    np.testing.assert_allclose(err.mean(axis=0), np.asarray(mo.mean[0]), atol=float(5 * sd.max() / 63))
    np.testing.assert_allclose(err.std(axis=0), sd, rtol=0.05)
    assert abs(det.mean() - float(mo.p_detect[0])) < 0.03


def test_quadratic_residual_range_term_scales_the_estimate_only():
    """The quadratic term multiplies the estimate by one factor < 1; nothing else moves."""
    rng = np.random.default_rng(SEED)
    fb, fs = N.fabrication_terms(jnp.asarray(rng.normal(0, 0.03 * C.INCH, (5, 2)), jnp.float32))
    n_c = jnp.asarray([0.0, 0.0, -1.0])
    tgt = N.TargetView(jnp.asarray([0.2, -0.1, 10.0]) * C.INCH, jnp.asarray([1.0, 0.0, 0.0]),
                       jnp.asarray([0.0, 1.0, 0.0]) * -1.0, n_c)
    intr = N.intrinsics("12mm")
    key = jax.random.PRNGKey(SEED)
    base = TRUE.replace(fab_residual_range_quad_gain=0.0)
    o0 = N.observe(base, key, jnp.zeros(3), jnp.eye(3), tgt, 1.0, intr, fb, 0.0, fs)
    o1 = N.observe(base.replace(fab_residual_range_quad_gain=5.0), key, jnp.zeros(3), jnp.eye(3), tgt, 1.0,
                   intr, fb, 0.0, fs)
    assert bool(o0.detected) == bool(o1.detected)
    ratio = np.asarray(o1.position) / np.asarray(o0.position)
    g0 = (base.fab_scale_gain * float(fs[0]) + base.fab_aniso_gain * float(fs[1])
          + base.fab_residual_range_gain * float(fs[2]) / N.TARGET_EXTENT)
    want = 1.0 - 5.0 * (float(fs[2]) / N.TARGET_EXTENT) ** 2 / (1.0 - g0)
    np.testing.assert_allclose(ratio, want, rtol=1e-5)
    assert want < 1.0
    np.testing.assert_array_equal(np.asarray(o1.angles), np.asarray(o0.angles))
    # Its default (0) is the model without it.
    assert N.NoiseModelParams().fab_residual_range_quad_gain == 0.0


def test_calibration_recovers_known_parameters(synthetic, tmp_path):
    names, reasons = PR.identifiable_parameters(synthetic)
    assert set(TOLERANCES) <= set(names)
    assert "shadow_gain" not in names and "kept" in reasons["shadow_gain"]
    out = tmp_path / "fit.json"
    res = FT.calibrate(synthetic, out, start=N.NoiseModelParams(), names=names, steps=1500)
    assert res.nll_end < res.nll_start
    # The fit is at least as likely as the truth (within float32 rounding).
    nll_true = float(L.negative_log_likelihood(TRUE, L.batch_from_table(synthetic)))
    assert res.nll_end <= nll_true + 1e-3
    for name, (kind, tol) in TOLERANCES.items():
        want, got = getattr(TRUE, name), getattr(res.params, name)
        err = abs(got - want) / want if kind == "rel" else abs(got - want)
        assert err <= tol, f"{name}: fitted {got:.4g}, true {want:.4g} ({kind} error {err:.3g} > {tol})"
    # Each checked parameter starts outside its tolerance: the check is the fit's work.
    started = PR.start_params(N.NoiseModelParams(), names)
    for name, (kind, tol) in TOLERANCES.items():
        want, s0 = getattr(TRUE, name), getattr(started, name)
        assert (abs(s0 - want) / want if kind == "rel" else abs(s0 - want)) > tol, f"{name} starts within {tol}"
    # Unfitted parameters keep the start values; the file is the loader's format.
    assert res.params.angle_sigma_deg == N.NoiseModelParams().angle_sigma_deg
    loaded = N.NoiseModelParams.load_json(out)
    assert loaded.to_dict() == pytest.approx(res.params.to_dict())
    assert set(json.loads(out.read_text())) == set(N.NoiseModelParams.field_names())


def test_unidentified_parameters_are_kept(synthetic):
    # 12 in at intensity 1: exposure 1, far from both the under-lit and the bleeding edge.
    clean = synthetic[(synthetic["dot_sigma_in"] == 0.0) & (synthetic["intensity"] == 1.0)
                      & (synthetic["range_in"] == 12.0)]
    names, reasons = PR.identifiable_parameters(clean)
    assert "pixel_sigma_px" in names
    for nm in ("fab_gain", "fab_aniso_gain", "fab_fit_limit_px", "exposure_bleed", "exposure_min"):
        assert nm not in names, reasons[nm]


def test_tiny_rendered_grid_calibrates_and_reports(tmp_path, plan):
    from asal_batch.vision.validation.run import run_validation

    res = run_validation(tmp_path, grid="tiny", seed=SEED, progress=False, steps=300, plan=plan)
    cal = res["calibration"]
    assert cal.n_images == 12 and cal.n_detected >= 8
    assert cal.nll_end < cal.nll_start
    for name in ("images.csv", "cells.csv", "cells.md", "calibration.md", "noise_params.json",
                 "noise_params_target.json", "acceptance.csv", "performance.md", "report.md", "errors_hist_qq.png",
                 "detection_vs_range.png", "spread_vs_range.png", "outliers.csv", "outliers.md",
                 "outlier_onset.png"):
        path = tmp_path / name
        assert path.is_file() and path.stat().st_size > 0, name
        assert name in res["files"]
    import pandas as pd

    images = pd.read_csv(tmp_path / "images.csv")
    assert len(images) == res["n_images"] == 18
    assert set(L.REQUIRED_COLUMNS) <= set(images.columns)
    assert set(images["split"]) == {"fit", "held_out"}
    assert N.NoiseModelParams.load_json(tmp_path / "noise_params.json") == res["params"]
    assert N.NoiseModelParams.load_json(tmp_path / "noise_params_target.json") == res["params_target"]
    from asal_batch.vision import render as R

    perf = (tmp_path / "performance.md").read_text()
    assert "images/s" in perf
    assert f"renders: supersample [{R.SUPERSAMPLE}], fitted take [{R.FITTED_TAKE}]" in perf
    assert set(images["supersample"]) == {R.SUPERSAMPLE}
    assert "Acceptance" in (tmp_path / "calibration.md").read_text()
    assert "Matched episodes" in (tmp_path / "report.md").read_text()


def test_rendering_workers_give_the_same_images(plan):
    """Every draw depends on (seed, cell, image) only: two rendering processes give the one-process table."""
    from asal_batch.vision.validation.grid import build_grid
    from asal_batch.vision.validation.shooter import render_images

    cells = build_grid("tiny")
    one, _ = render_images(cells, 1, seed=SEED, progress=False, plan=plan)
    two, _ = render_images(cells, 1, seed=SEED, progress=False, plan=plan, workers=2)
    cols = [c for c in one.columns if not c.startswith("t_")]  # the per-image timings differ
    import pandas as pd

    pd.testing.assert_frame_equal(one[cols], two[cols])
    with pytest.raises(ValueError, match="workers"):
        render_images(cells, 1, progress=False, plan=plan, workers=0)


#: A dot-level model to recover: centroid noise, an apparent dot plane
#: 0.3 mm back, 5 % outliers (small enough that the pipeline limit rejects
#: none of them), housing-light exposure.
TRUE_DOT = N.NoiseModelParams(dot_model=1.0, exposure_model=1.0, bleed_reach_law=1.0, dot_sigma_px=0.06,
                              dot_plane_offset_m=3e-4,
                              outlier_prob=0.05, fab_fit_limit_px=1.5, fab_fit_width=0.05, exposure_bleed=1.8,
                              exposure_bleed_width=0.05, exposure_min=0.2)
DOT_TOLERANCES = {
    "dot_sigma_px": ("rel", 0.10),
    "dot_plane_offset_m": ("abs", 6e-5),
    "outlier_prob": ("abs", 0.015),
    "exposure_bleed": ("rel", 0.10),
}


def test_dot_level_calibration_recovers_known_parameters():
    """720 images drawn from TRUE_DOT (seed 11): the dot-level fit recovers its parameters within DOT_TOLERANCES."""
    table = S.synthetic_table(TRUE_DOT, [12.0, 9.0, 7.0, 5.75], [0.3, 1.0, 2.5], [0.0, 0.01], 30, seed=11)
    start = N.NoiseModelParams(fab_fit_limit_px=1.5, fab_fit_width=0.05, exposure_bleed_width=0.05,
                               exposure_min=0.2)
    # The maximum-likelihood stage alone: in cells of 30 poses a 5 % tail is
    # mostly absent, and the spread stage matches the sample spreads it sees
    # (it fits outlier_prob 0.026 here), not the population's.
    res = FT.calibrate(table, start=start, names=list(DOT_TOLERANCES), steps=800, dot_model=True,
                      spread_weight=0.0)
    assert res.params.dot_model == 1.0 and res.params.exposure_model == 1.0
    for name, (kind, tol) in DOT_TOLERANCES.items():
        want, got = getattr(TRUE_DOT, name), getattr(res.params, name)
        err = abs(got - want) / want if kind == "rel" else abs(got - want)
        assert err <= tol, f"{name}: fitted {got:.4g}, true {want:.4g} ({kind} error {err:.3g} > {tol})"


#: The centroid-noise parameters the spread tests fit.
SPREAD_TEST_NAMES = ["dot_sigma_px", "outlier_prob", "dot_plane_offset_m"]


@pytest.fixture(scope="module")
def heavy_tail():
    """480 images drawn from TRUE_DOT (seed 5); 4 % of the detected poses get an extra 15x-noise error."""
    # Bleeding as the power law with no size term: no cell loses most of its poses.
    table = S.synthetic_table(TRUE_DOT.replace(outlier_prob=0.0, bleed_reach_law=0.0), [12.0, 7.0], [0.3, 1.0],
                              [0.0, 0.01], 60, seed=5)
    mo = L.image_moments(TRUE_DOT, L.batch_from_table(table))
    sigma = np.asarray(mo.sigma, float)
    rng = np.random.default_rng(5)
    det = table["detected"].to_numpy(bool)
    hit = det & (rng.random(len(table)) < 0.04)
    extra = rng.normal(size=(len(table), 3)) * 15.0 * sigma * hit[:, None]
    for j, ax in enumerate("xyz"):
        table[f"est_{ax}_m"] = table[f"est_{ax}_m"] + extra[:, j]
    return table


def test_predictive_sigma_is_the_std_of_the_model_draws():
    """Moments.predictive_sigma is the std of the distribution the likelihood and the sampling check draw from.

    Two IPPE branches 2 mm apart, kept with probability 0.3, and a 10 % outlier
    rate with scale 5: an outlier scales the centroid noise, not the distance
    between the branches. 400,000 draws (seed 3) give the std to about 0.2 %;
    tolerance 1 %. Inflating the branch term by the outlier factor as well
    (the old formula) overstates it by 75-84 % per axis here.
    """
    n = 400_000
    sigma = np.full((n, 3), 1e-4)
    mean = np.zeros((n, 3))
    alt = np.tile([2e-3, -1e-3, 5e-3], (n, 1))
    q, pi, k = 0.3, 0.1, 5.0
    mo = L.Moments(mean=jnp.asarray(mean), sigma=jnp.asarray(sigma), p_detect=jnp.ones(n), in_view=jnp.ones(n, bool),
                   p_lit=jnp.ones(n), p_bleed=jnp.zeros(n), p_fit=jnp.ones(n), mean_alt=jnp.asarray(alt),
                   p_alt=jnp.full(n, q), p_outlier=jnp.full(n, pi))
    rng = np.random.default_rng(3)
    branch = rng.random(n) < q
    out = rng.random(n) < pi
    draws = np.where(branch[:, None], alt, mean) + sigma * np.where(out, k, 1.0)[:, None] * rng.standard_normal((n, 3))
    got = np.asarray(mo.predictive_sigma(k), float)[0]
    np.testing.assert_allclose(got, draws.std(axis=0), rtol=0.01)
    old = np.asarray(mo.mixture_sigma(), float)[0] * np.sqrt(1 - pi + pi * k**2)
    assert np.all(old > 1.7 * draws.std(axis=0))


def test_spread_loss_is_the_cell_spread_mismatch(heavy_tail):
    """spread_loss equals the mean squared log ratio of model to pipeline sd, cell by cell, computed directly."""
    table = heavy_tail
    batch = L.batch_from_table(table)
    groups = L.spread_groups(table, batch)
    mo = L.image_moments(TRUE_DOT, batch)
    ps = np.asarray(mo.predictive_sigma(TRUE_DOT.outlier_scale), float)
    mean = np.asarray(mo.mixture_mean(), float)
    err = np.asarray(batch.err, float)
    det = table["detected"].to_numpy(bool)
    sq = []
    for idx in table[det].groupby(["cell", "side"]).indices.values():
        rows = np.flatnonzero(det)[idx]
        if len(rows) < L.SPREAD_MIN_IMAGES:
            continue
        model = np.sqrt(np.mean(ps[rows] ** 2, axis=0) + mean[rows].var(axis=0))
        sq.append(np.log(model / err[rows].std(axis=0, ddof=1)) ** 2)
    assert len(sq) == int(np.sum(np.asarray(groups.use))) >= 6
    want = float(np.mean(sq))
    got = float(L.spread_loss(TRUE_DOT, batch, groups))
    assert got == pytest.approx(want, rel=1e-3), (got, want)
    assert L.spread_groups(table.drop(columns=["cell"])) is None


def test_spread_stage_matches_the_cell_spreads(heavy_tail):
    """After maximum likelihood, the spread stage at least halves the spread loss (seen: 0.205 -> 0.079)."""
    start = TRUE_DOT.replace(dot_sigma_px=0.05, outlier_prob=0.01, dot_plane_offset_m=0.0)
    res = FT.calibrate(heavy_tail, start=start, names=SPREAD_TEST_NAMES, steps=400, dot_model=True)
    assert res.spread_weight == FT.SPREAD_WEIGHT
    assert set(res.spread_names) == {"dot_sigma_px", "outlier_prob"}
    assert res.spread_end < 0.5 * res.spread_ml, (res.spread_ml, res.spread_end)
    # It keeps at least 90 % of the likelihood's gain over the start (seen: 97 %).
    assert res.nll_start - res.nll_end >= 0.9 * (res.nll_start - res.nll_ml), (res.nll_start, res.nll_ml, res.nll_end)
    ml = FT.calibrate(heavy_tail, start=start, names=SPREAD_TEST_NAMES, steps=400, dot_model=True, spread_weight=0)
    assert ml.spread_weight == 0.0 and ml.nll_ml == ml.nll_end
    assert ml.spread_end == pytest.approx(res.spread_ml, rel=1e-4)
    with pytest.raises(ValueError, match="spread_weight"):
        FT.calibrate(heavy_tail, names=SPREAD_TEST_NAMES, dot_model=True, spread_weight=-1.0)


def test_cross_validation_prefers_the_spread_stage(heavy_tail):
    """Leaving each range out in turn, weight 30 predicts the left-out cells' spreads better than weight 0."""
    start = TRUE_DOT.replace(dot_sigma_px=0.05, outlier_prob=0.01, dot_plane_offset_m=0.0)
    cv = FT.cross_validate_spread_weight(heavy_tail, [0.0, 30.0], steps=300, start=start)
    assert list(cv["weight"]) == [0.0, 30.0] and (cv["n"] > 0).all()
    loss = dict(zip(cv["weight"], cv["cv_spread_loss"]))
    assert loss[30.0] < 0.7 * loss[0.0], loss
    with pytest.raises(ValueError, match="two values"):
        FT.cross_validate_spread_weight(heavy_tail[heavy_tail["range_in"] == 12.0], [0.0])


def test_exact_model_misses_shrink_with_the_sample():
    """The sampling check: an exact model fails the 20 % spread test often in 10-pose cells, rarely in 200-pose ones.

    Perfect targets (the spread is the centroid noise alone), 4 cells, seeds 3
    and 4, 100 replicates each. With 10 poses a sample std is good to about
    24 %, so about 40 % of the cell-axes miss (seen: 1.7 of 4 in x); with 200 to
    about 5 %, so almost none do (seen: 0.04; no miss at all in 95 %).
    """
    # No outliers, no apparent-plane bias: each pose's spread is its centroid noise.
    params = TRUE_DOT.replace(outlier_prob=0.0, dot_plane_offset_m=0.0)

    def misses(n, seed):
        # Tilted 20 deg (sigma): the two IPPE branches far apart, no branch flips.
        table = S.synthetic_table(params, [12.0, 9.0], [0.3, 0.6], [0.0], n, seed=seed, tilt_sigma_deg=20.0)
        table["split"] = "held_out"
        # min_poses 5: the 10-pose cells are judged too (the report's MIN_POSES would skip them).
        return A.exact_model_misses(table, params, reps=100, seed=seed, min_poses=5)

    small, large = misses(10, 3), misses(200, 4)
    n_checks = 4  # cells x 1 side
    assert small["spread x"] > 0.3 * n_checks, small
    assert large["spread x"] < 0.1 * n_checks and large["P(no miss)"] > 0.5, large


def test_shipped_calibration_is_reproduced_from_the_shipped_images(tmp_path):
    """studies/noise_params_calibrated.json is what reanalyse fits on studies/validation_images.csv.gz.

    Every fitted parameter within 1 % (relative, or 1e-4 absolute near 0;
    seen: identical), and the held-out acceptance the README states, with one
    check of slack per criterion (seen: detection 56/56, spread 45/45/45,
    bias 45/45/45, on 480 poses per held-out cell).
    """
    from pathlib import Path

    from asal_batch.vision.validation.run import reanalyse

    root = Path(__file__).resolve().parents[1] / "studies"
    res = reanalyse(root / "validation_images.csv.gz", tmp_path)
    shipped = N.NoiseModelParams.load_json(root / "noise_params_calibrated.json")
    for name in res["calibration"].names:
        got, want = float(getattr(res["params"], name)), float(getattr(shipped, name))
        assert abs(got - want) <= max(0.01 * abs(want), 1e-4), (name, got, want)
    acc = res["acceptance"]
    assert acc["detection"][0] >= 55 and acc["detection"][1] == 56, acc
    for ax in "xyz":
        assert acc[f"spread {ax}"][0] >= 44 and acc[f"bias {ax}"][0] >= 44, acc


def test_spread_and_bias_are_judged_from_min_poses():
    """A cell with fewer than MIN_POSES detected poses gets no spread or bias verdict; one with MIN_POSES does."""
    import pandas as pd

    rows = []
    for n_det in (CR.MIN_POSES - 1, CR.MIN_POSES):
        row = {"cell": f"c{n_det}", "side": "l", "split": "held_out", "lens": "12mm", "range_in": 10.5,
               "light": "variable", "dot_sigma_in": 0.0, "mask_sigma_in": 0.0, "n_images": 480,
               "n_detected": n_det, "pipe_det_rate": n_det / 480, "calibrated_p_det": n_det / 480}
        for ax in "xyz":
            row.update({f"pipe_sd_{ax}_in": 1e-3, f"calibrated_sd_{ax}_in": 1.5e-3,
                        f"pipe_bias_{ax}_in": 0.0, f"calibrated_bias_{ax}_in": 0.0})
        rows.append(row)
    acc = A.acceptance_table(pd.DataFrame(rows))
    few, enough = acc.iloc[0], acc.iloc[1]
    assert few["spread_pass_x"] is None and few["bias_pass_x"] is None and bool(few["det_pass"])
    assert enough["spread_pass_x"] is False and enough["bias_pass_x"] is True  # ratio 1.5: a spread miss
    assert A.acceptance_summary(acc)["spread x"] == (0, 1)
    assert A.acceptance_table(pd.DataFrame(rows), min_poses=5)["spread_pass_x"].tolist() == [False, False]


def test_spread_interval_covers_heavy_tailed_spreads():
    """The spread interval, widened by the sample kurtosis, covers a heavy-tailed std about 90 % of the time.

    Student t with 6 degrees of freedom (excess kurtosis 3), 200 values, 1000
    samples (seed 7). Seen: 0.88 of the widened 90 % intervals contain the
    true std against 0.75 of the normal (chi-square) ones; asserted: >= 0.85
    and <= 0.80.
    """
    import pandas as pd


    rng = np.random.default_rng(7)
    dof, n, reps = 6, 200, 1000
    true = np.sqrt(dof / (dof - 2))
    wide = normal = 0
    for _ in range(reps):
        x = rng.standard_t(dof, n)
        sd = x.std(ddof=1)
        lo, hi = A.spread_ci(sd, n, kurtosis=float(pd.Series(x).kurt()))
        wide += lo <= true <= hi
        lo, hi = A.spread_ci(sd, n)
        normal += lo <= true <= hi
    assert wide / reps >= 0.85 and normal / reps <= 0.80, (wide / reps, normal / reps)
    # Light tails: the normal interval itself.
    assert A.spread_ci(1.0, 100, kurtosis=-0.5) == A.spread_ci(1.0, 100)


def test_outlier_onset_table_shows_where_the_outliers_start():
    """acceptance.outlier_onset_table: agrees with the model that drew the table, exposes one without the onset.

    The table is drawn (seed 11, 150 poses per cell, 12 in) from a model whose
    images turn into 5x outliers with probability 0.6 once the brightest dot
    passes exposure 1; intensities 0.5 and 1.6 put its images well below and
    well above that. Against the drawing model no bin of 30 images or more
    has its 95 % interval miss the model's rate by more than 0.03 (Wilson
    intervals of a correct model miss about 1 bin in 20). Against the same
    model with ``dot_saturated_outlier_prob`` 0, every bright bin (exposure
    > 1.05) lies above the model's rate, and a dim bin does not.
    """
    truth = TRUE_DOT.replace(outlier_prob=0.0, dot_saturated_outlier_prob=0.6, dot_outlier_exposure=1.0,
                             exposure_bleed=6.0)
    table = S.synthetic_table(truth, [12.0], [0.5, 1.6], [0.0], 150, seed=11)
    onset = A.outlier_onset_table(table, truth)
    assert set(onset.columns) >= {"side", "exposure_lo", "exposure_hi", "n", "pipe_rate", "pipe_lo", "pipe_hi",
                                  "model_rate"}
    assert onset["n"].sum() == int(table["detected"].sum())
    big = onset[onset["n"] >= 30]
    bright, dim = big[big["exposure_lo"] >= 1.05], big[big["exposure_hi"] <= 0.95]
    assert len(bright) and len(dim), onset
    assert (bright["model_rate"] > 0.3).all() and (dim["model_rate"] < 0.01).all(), onset
    gap = np.maximum(big["pipe_lo"] - big["model_rate"], big["model_rate"] - big["pipe_hi"])
    assert (gap < 0.03).all(), onset

    no_onset = A.outlier_onset_table(table, truth.replace(dot_saturated_outlier_prob=0.0))
    nb = no_onset[(no_onset["n"] >= 30) & (no_onset["exposure_lo"] >= 1.05)]
    nd = no_onset[(no_onset["n"] >= 30) & (no_onset["exposure_hi"] <= 0.95)]
    assert len(nb) and (nb["pipe_lo"] > nb["model_rate"]).all(), no_onset
    assert (nd["pipe_lo"] <= nd["model_rate"]).all(), no_onset
    with pytest.raises(ValueError, match="z_limit"):
        A.outlier_onset_table(table, truth, z_limit=0.0)
    with pytest.raises(ValueError, match="bins"):
        A.outlier_onset_table(table, truth, bins=(1.0,))


def test_full_grid_appends_the_fit_only_levels_after_the_other_cells():
    """The fit-only fixed levels come after every other cell (so the shipped table's draws, keyed by
    cell index, are those of the grid without them), only on fit ranges, one cell per lens, fit
    range and level; the held-out part is the same as without them."""
    grid = G.build_grid("full")
    g = G.GRIDS["full"]
    extra_levels = g["fit_fixed_levels"]
    fit_ranges = [r for r in g["ranges"] if r not in g["held_out"]]
    n_extra = len(g["lenses"]) * len(fit_ranges) * len(extra_levels)
    base, extra = grid[:-n_extra], grid[-n_extra:]
    assert all(c.split == "fit" and c.lighting == "fixed" and c.level in extra_levels for c in extra)
    assert all(c.range_in in fit_ranges for c in extra)
    assert not any(c.lighting == "fixed" and c.level in extra_levels for c in base)
    assert len({c.name for c in grid}) == len(grid)
    G.GRIDS["plain_check"] = {k: v for k, v in g.items() if k != "fit_fixed_levels"}
    try:
        assert [c.name for c in G.build_grid("plain_check")] == [c.name for c in base]
    finally:
        del G.GRIDS["plain_check"]


def test_blur_margin_fit_is_bounded_by_one_full_well_of_bloom():
    """The blur margin's free parameter maps every real to (0, BLEED_BLUR_MAX_PX) and round-trips a value."""
    for x in (-50.0, 0.0, 50.0):
        v = float(PR.from_free("bleed_blur_px", jnp.asarray(x)))
        assert 0.0 <= v <= PR.BLEED_BLUR_MAX_PX, (x, v)
    assert abs(float(PR.from_free("bleed_blur_px", jnp.asarray(PR.to_free("bleed_blur_px", 4.18)))) - 4.18) < 1e-4
    assert PR.BLEED_BLUR_MAX_PX == N.BLOOM_PX_PER_FULLWELL
