"""The OpenCV pose pipeline and the CCD model, on rendered install-5 images.

Install 5 (B1-T0) is a two-receptacle install: the left camera sees its own
target and a second, similarly oriented target of node T0 (the paper's §7
multiple-target case); the right camera sees its own target only, which
appears turned 180 deg relative to the left one (its receptacle points the
other way along the strut).

Renders run with shadows off (speed; the shadow bias is the noise model's
business) through :func:`asal_batch.vision.validation.shooter.make_shooter` (HDR radiance as
:func:`asal_batch.vision.render.render_radiance`, so that the CCD model sees
over-exposure; only the rendering camera's housing lit). Seeds: CCD noise seed 7 unless stated.
Tolerances: 0.05 in per axis on the target centre (the brief), 1 px on dot
identification.
"""

from __future__ import annotations

import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.vision import ccd
from asal_batch.vision import pipeline as P
from asal_batch.sensing import variable_intensity
from asal_batch.vision.validation.shooter import make_shooter

INSTALL = 5
#: Target-centre tolerance per camera axis [in] (the brief; the paper's pose
#: estimator was good to +/-0.25 in, §3).
POS_TOL_IN = 0.05
#: Dot identification tolerance [px].
DOT_TOL_PX = 1.0
SEED = 7
FIXED = 1.0  # the light level that suits 12 in (paper §7)


def _variable(range_in: float) -> float:
    return float(variable_intensity(range_in * C.INCH))


@pytest.fixture(scope="module")
def shoot(plan, install5_shooter):
    """Module-wide cached :func:`asal_batch.vision.validation.shooter.make_shooter` on the session's install-5 shooter."""
    return make_shooter(plan, INSTALL, shooter=install5_shooter)


def _rgb8(radiance: np.ndarray) -> np.ndarray:
    """The plain 8-bit render (what render_cameras returns) from the radiance."""
    return np.clip(np.rint(radiance * 255.0), 0, 255).astype(np.uint8)


def _check_position(res, truth_centre, label):
    assert res.status == "ok", f"{label}: {res.status} ({res.message})"
    err_in = (res.position - truth_centre) / C.INCH
    assert np.all(np.abs(err_in) < POS_TOL_IN), f"{label}: centre error {err_in} in"
    return err_in


# ---------------------------------------------------------------------------
# (a) clean renders of a known pose
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("range_in", [C.VAP_RANGE_IN, 8.0])
@pytest.mark.parametrize("cam", ["cam_l", "cam_r"])
def test_clean_render_recovers_target_centre(shoot, range_in, cam):
    """12 mm lens, tool at the VAP and at 8 in, no CCD model: centre within 0.05 in."""
    shot = shoot(range_in, _variable(range_in))
    truth = shot["cams"][cam]
    res = P.estimate_pose(_rgb8(shot["radiance"][cam]), lens="12mm", expected=truth["expected"])
    _check_position(res, truth["centre"], f"{cam} at {range_in} in")
    assert np.abs(res.dots_px - truth["dots_px"]).max() < DOT_TOL_PX
    assert res.patterns[res.chosen].expected_index >= 0
    assert truth["expected"][res.patterns[res.chosen].expected_index].name == "own"
    assert res.reproj_err_px[0] < 0.5


def test_both_ippe_solutions_exposed(shoot):
    """Both planar solutions agree on the translation; they differ in attitude."""
    shot = shoot(C.VAP_RANGE_IN, 1.0)
    res = P.estimate_pose(ccd.expose(shot["radiance"]["cam_l"], seed=SEED),
                          expected=shot["cams"]["cam_l"]["expected"])
    assert res.ok and res.rvecs.shape == (2, 3) and res.tvecs.shape == (2, 3)
    assert np.all(np.abs(res.tvecs[0] - res.tvecs[1]) / C.INCH < POS_TOL_IN)
    assert res.reproj_err_px[0] <= res.reproj_err_px[1]
    assert not np.allclose(res.angles[0], res.angles[1], atol=np.radians(0.5))


# ---------------------------------------------------------------------------
# (b) lighting: fixed level bleeds at 5.75 in, variable schedule works
# ---------------------------------------------------------------------------
def test_fixed_light_bleeds_at_pose_e(shoot):
    """Paper §7: the 12-in light level saturates the CCD at 5.75 in; the dots bleed."""
    shot = shoot(C.POSE_E_RANGE_IN, FIXED)
    image = ccd.expose(shot["radiance"]["cam_l"], seed=SEED)
    res = P.estimate_pose(image, expected=shot["cams"]["cam_l"]["expected"])
    assert res.status in ("bled", "too_few_dots"), res.status
    assert res.position is None and res.rvecs is None
    assert res.saturated
    obs = res.as_observation()
    assert not obs["detected"] and obs["bled"] == (res.status == "bled")
    assert np.all(np.isnan(obs["position"]))


def test_fixed_light_does_not_bleed_at_vap(shoot):
    """The same level at 12 in is the one that suits: no saturation, pose ok."""
    shot = shoot(C.VAP_RANGE_IN, FIXED)
    image = ccd.expose(shot["radiance"]["cam_l"], seed=SEED)
    res = P.estimate_pose(image, expected=shot["cams"]["cam_l"]["expected"])
    _check_position(res, shot["cams"]["cam_l"]["centre"], "fixed light at 12 in")
    chosen = res.patterns[res.chosen]
    assert all(res.blobs[i].saturated_px == 0 for i in chosen.blob_indices)


@pytest.mark.parametrize("range_in", [12.0, 9.0, C.POSE_E_RANGE_IN])
@pytest.mark.parametrize("cam", ["cam_l", "cam_r"])
def test_variable_light_succeeds(shoot, range_in, cam):
    """Paper §7 fix: intensity scaled by (range / 12 in)^2 keeps the dots apart."""
    shot = shoot(range_in, _variable(range_in))
    truth = shot["cams"][cam]
    res = P.estimate_pose(ccd.expose(shot["radiance"][cam], seed=SEED), expected=truth["expected"])
    _check_position(res, truth["centre"], f"{cam} variable light at {range_in} in")
    assert np.abs(res.dots_px - truth["dots_px"]).max() < DOT_TOL_PX


# ---------------------------------------------------------------------------
# (c) orientation and target selection
# ---------------------------------------------------------------------------
def test_turned_target_told_apart(shoot):
    """The right camera's own target, expected as a receptacle pointing the other
    way (u reversed), is reported as turned, not used."""
    shot = shoot(C.VAP_RANGE_IN, 1.0)
    truth = shot["cams"]["cam_r"]
    image = ccd.expose(shot["radiance"]["cam_r"], seed=SEED)
    own = truth["expected"][[e.name for e in truth["expected"]].index("own")]
    ok = P.estimate_pose(image, expected=[own])
    assert ok.status == "ok"
    flipped = P.ExpectedTarget(own.centre_px, -own.u_dir_px, own.midpoint_distance, "other way")
    res = P.estimate_pose(image, expected=[flipped])
    assert res.status == "turned" and res.position is None
    assert res.patterns and res.patterns[0].turned
    # The right camera's own target is itself turned relative to the left camera's.
    left_own = next(e for e in shot["cams"]["cam_l"]["expected"] if e.name == "own")
    assert float(np.dot(own.u_dir_px, left_own.u_dir_px)) < -0.9


def test_image_turned_180_keeps_dot_identity(shoot):
    """Turning the image 180 deg (the target turned about its normal, nearly):
    the dots keep their identity and the expected orientation rejects it."""
    shot = shoot(C.VAP_RANGE_IN, 1.0)
    truth = shot["cams"]["cam_r"]
    image = ccd.expose(shot["radiance"]["cam_r"], seed=SEED)
    turned = image[::-1, ::-1].copy()
    flip = np.array([C.IMAGE_WIDTH_PX - 1.0, C.IMAGE_HEIGHT_PX - 1.0])
    res_any = P.estimate_pose(turned)  # no expectation: either orientation accepted
    assert res_any.ok
    assert np.abs(res_any.dots_px - (flip - truth["dots_px"])).max() < DOT_TOL_PX
    own = next(e for e in truth["expected"] if e.name == "own")
    moved = P.ExpectedTarget(flip - own.centre_px, own.u_dir_px, 0.0, "own")
    assert P.estimate_pose(turned, expected=[moved]).status == "turned"


def test_selection_rule_closest_to_midpoint(shoot):
    """Two patterns in the left camera: the paper's rule picks by the database
    distance to the end-effector midpoint; without a database it is ambiguous."""
    shot = shoot(C.VAP_RANGE_IN, 1.0)
    truth = shot["cams"]["cam_l"]
    image = ccd.expose(shot["radiance"]["cam_l"], seed=SEED)
    res = P.estimate_pose(image, expected=truth["expected"])
    assert res.ok and len(res.patterns) == 2
    assert truth["expected"][res.patterns[res.chosen].expected_index].name == "own"
    # Make the other target the closer one in the database: the rule follows.
    other = next(p.expected_index for p in res.patterns
             if truth["expected"][p.expected_index].name != "own")
    swapped = [P.ExpectedTarget(e.centre_px, e.u_dir_px, 0.0 if i == other else 1.0, e.name)
               for i, e in enumerate(truth["expected"])]
    res2 = P.estimate_pose(image, expected=swapped)
    assert res2.ok and res2.patterns[res2.chosen].expected_index == other
    assert np.linalg.norm(res2.position - res.position) > 0.5 * C.INCH
    assert P.estimate_pose(image).status == "ambiguous"
    # Given only its own target, the sagged node puts both patterns about equally
    # far from the expected position; the key's u direction tells them apart.
    own = [e for e in truth["expected"] if e.name == "own"]
    res3 = P.estimate_pose(image, expected=own)
    assert res3.ok and np.allclose(res3.position, res.position)


# ---------------------------------------------------------------------------
# (d) nothing to see
# ---------------------------------------------------------------------------
def test_no_target_when_looking_away(shoot):
    """End-effector yawed 180 deg at the VAP: the cameras look out of the truss."""
    shot = shoot(C.VAP_RANGE_IN, 1.0, 180.0)
    for cam in ("cam_l", "cam_r"):
        res = P.estimate_pose(ccd.expose(shot["radiance"][cam], seed=SEED))
        assert res.status == "no_target", (cam, res.status, res.message)


def test_no_target_in_dark_noisy_frame():
    """Lights off: only read and shot noise, which the threshold floor rejects."""
    dark = np.full((C.IMAGE_HEIGHT_PX, C.IMAGE_WIDTH_PX), 0.02, np.float32)
    res = P.estimate_pose(ccd.expose(dark, seed=SEED))
    assert res.status == "no_target" and res.position is None


def test_dot_cut_by_the_image_border_is_rejected():
    """A dot half out of the frame would pull the pose by a radius: its blob is rejected as "border"."""
    img = np.zeros((C.IMAGE_HEIGHT_PX, C.IMAGE_WIDTH_PX), np.uint8)
    yy, xx = np.mgrid[:C.IMAGE_HEIGHT_PX, :C.IMAGE_WIDTH_PX]
    for cx, cy in ((300, 200), (300, C.IMAGE_HEIGHT_PX - 4)):
        img[(xx - cx) ** 2 + (yy - cy) ** 2 <= 12**2] = 200
    blobs, _ = P.find_blobs(img)
    by_row = sorted(blobs, key=lambda b: b.centroid[1])
    assert [b.reason for b in by_row] == ["", "border"]
    assert by_row[0].accepted and not by_row[1].accepted


# ---------------------------------------------------------------------------
# CCD model and annotation
# ---------------------------------------------------------------------------
def _disc(level: float, radius: float = 10.0, size: int = 121) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size] - size // 2
    return np.where(xx**2 + yy**2 <= radius**2, level, 0.0).astype(np.float32)


def test_bracketed_radiance_is_linear_over_white(shoot):
    """With the fitted take, over-white radiance is the light's, not terraces of the dimmed take.

    (render.bracketed_radiance, ``fitted=True``, the default; the two-take
    bracket of ``fitted=False`` leaves the terraces.)

    Shading is linear in the lights: the 12 mm right camera at 7.5 in with
    intensity 1.0 (dots up to ~2.6x white) must equal, where it is over
    white, 4x the same view at 0.25 (nothing clipped), the room light (not
    scaled by the housing intensity) taken once. Tolerance: RMS 0.02 of
    white. Measured: 0.016 with the fitted take (its 8-bit step is ~2.6/255,
    the reference's 4/255); 0.025 from the headroom-16 take alone, whose
    levels are 16/255 = 0.063 apart.
    """
    sh = shoot.shooter
    sh.set_pose(sh.tool_pose(7.5))
    takes = {}
    for level in (0.0, 0.25, 1.0):
        sh.set_intensity(level)
        takes[level] = sh.radiance("r", fitted=True)
    room, lo, hi = takes[0.0], takes[0.25], takes[1.0]
    assert lo.max() < 254 / 255  # the reference clipped nowhere
    assert hi.max() > 1.5  # the test view is over white
    linear = room + 4.0 * (lo - room)
    over = linear > 1.05  # over white, clear of the reference's rounding
    assert over.sum() > 1000
    rms = float(np.sqrt(np.mean((hi[over] - linear[over]) ** 2)))
    assert rms < 0.02, f"bracketed radiance off the linear one by RMS {rms:.4f} of white"


def _coverage_disc(cx: float, cy: float, r: float = 9.0, n: int = 64, ss: int = 8, peak: float = 200.0):
    """8-bit image of a disc whose edge pixels carry their area coverage (8 x 8 samples)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:n, 0:n]
    cov = np.zeros((n, n))
    for dy in o:
        for dx in o:
            cov += (xx + dx - cx) ** 2 + (yy + dy - cy) ** 2 <= r * r
    return np.clip(np.rint(cov / ss**2 * peak), 0, 255).astype(np.uint8)


def test_centroid_window_removes_pixel_locking():
    """A grey-weighted window centroid is linear in edge coverage; weighting above a high threshold is not.

    40 discs (radius 9 px, peak 200 DN) at random sub-pixel centres (seed 3),
    threshold 100 DN (half the peak, as Otsu's is when lit structure is in
    view). Measured RMS centroid error: 0.024 px weighted above the threshold,
    0.0022 px with a 2 px window. Tolerances: above 0.01 px and below 0.005 px.
    """
    import dataclasses

    rng = np.random.default_rng(3)
    errs = {0: [], 2: []}
    for _ in range(40):
        centre = 32 + rng.uniform(-0.5, 0.5, 2)
        img = _coverage_disc(*centre)
        for win, err in errs.items():
            pp = dataclasses.replace(P.PipelineParams(), otsu=False, min_threshold=100.0, centroid_window_px=win)
            (blob,) = [b for b in P.find_blobs(img, pp)[0] if b.accepted]
            err.append(blob.centroid - centre)
    rms = {win: float(np.sqrt(np.mean(np.square(e)))) for win, e in errs.items()}
    assert rms[0] > 0.01, rms
    assert rms[2] < 0.005, rms


def test_ccd_saturates_and_blooms_with_overexposure():
    params = ccd.CCDParams(gain=1.0, shot_noise=False, read_noise_e=0.0, psf_sigma_px=0.0)
    widths = []
    for level in (0.5, 0.99, 1.5, 2.0, 3.0):
        img = ccd.expose(_disc(level), params)
        assert img.max() <= 255
        widths.append(int(np.sum(img[60] > 0)))
    assert widths[0] == widths[1]  # below full well: no bloom
    assert widths[1] < widths[2] < widths[3] < widths[4]  # reach grows with exposure
    assert ccd.expose(_disc(3.0), params).max() == 255


def test_ccd_noise_is_seeded_and_has_expected_size():
    flat = np.full((200, 200), 0.5 / 0.85, np.float32)  # half full well at the default gain
    a = ccd.expose(flat, seed=SEED)
    assert np.array_equal(a, ccd.expose(flat, seed=SEED))
    assert not np.array_equal(a, ccd.expose(flat, seed=SEED + 1))
    p = ccd.CCDParams()
    e = 0.5 * p.full_well_e
    want_dn = np.sqrt(e + p.read_noise_e**2) * 255.0 / p.full_well_e
    assert abs(a.mean() - 127.5) < 0.5
    assert abs(a.std() - want_dn) < 0.15 * want_dn


def test_ccd_accepts_uint8_rgb():
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[20:28, 30:38] = 200
    img = ccd.expose(rgb, ccd.CCDParams(shot_noise=False, read_noise_e=0.0, psf_sigma_px=0.0))
    assert img.shape == (48, 64) and img.dtype == np.uint8
    assert img[24, 34] == round(200 * 0.85) and img[0, 0] == 0


def test_annotate_draws(shoot):
    shot = shoot(C.VAP_RANGE_IN, 1.0)
    image = ccd.expose(shot["radiance"]["cam_r"], seed=SEED)
    res = P.estimate_pose(image)
    out = P.annotate(image, res)
    assert out.shape == image.shape + (3,) and out.dtype == np.uint8
    assert np.count_nonzero(np.any(out != image[..., None], axis=2)) > 200
    failed = P.annotate(image, P.PoseResult(status="no_target", message="none"))
    assert failed.shape == out.shape


def test_bloom_moves_a_dot_only_once_its_plateau_passes_the_first_bloom_level(install5_shooter):
    """bloom.bloom_centroid_shifts: no shift below the CCD's first bloom level, a column shift at it.

    The brightest pixel of a dot is 1.13 times its model exposure (gain and
    the lamps), and the CCD model blooms from 1.1 full wells: at a
    brightest-dot exposure of 0.9 no pixel blooms and every centroid is the
    same with and without bloom (to 1e-9 px); at 0.98 the dots lit within a
    percent of it (model exposure 0.975-0.985) move along the CCD columns by
    more than 0.05 px on average (seen: 0.15-0.23 px over 12 poses), while
    their moves across the columns stay smaller. 3 poses of the 12 mm, 10.5 in
    cell, seed 1.
    """
    from asal_batch.vision.validation.bloom import bloom_centroid_shifts

    df = bloom_centroid_shifts([0.9, 0.98], lens="12mm", range_in=10.5, poses=3, shooter=install5_shooter)
    low = df[df["exposure"] == 0.9]
    assert len(low) == 3 * 5 * len(install5_shooter.sides), low
    assert np.all(np.abs(low[["dx_px", "dy_px"]].to_numpy()) < 1e-9), low
    hit = df[(df["exposure"] == 0.98) & df["dot_exposure"].between(0.975, 0.985)]
    assert len(hit) >= 3, df
    assert hit["dy_px"].abs().mean() > 0.05, hit
    assert hit["dy_px"].abs().mean() > hit["dx_px"].abs().mean(), hit
    # Below the bloom the pattern's scale is untouched; the reader of the scale
    # sees every fully matched image.
    from asal_batch.vision.validation.bloom import bloom_scale_changes

    sc = bloom_scale_changes(df)
    assert len(sc[sc["exposure"] == 0.9]) == 3 * len(install5_shooter.sides), sc
    assert np.all(np.abs(sc.loc[sc["exposure"] == 0.9, "scale"]) < 1e-9), sc
    with pytest.raises(ValueError, match="no variable-light"):
        bloom_centroid_shifts([1.0], range_in=11.0, poses=1, shooter=install5_shooter)
    with pytest.raises(ValueError, match="exposures"):
        bloom_centroid_shifts([0.0], poses=1, shooter=install5_shooter)


def test_bloom_scale_changes_reads_a_common_scale_change_and_ignores_a_common_shift():
    """bloom.bloom_scale_changes on made-up moves: a 0.2 % growth about the dots' mean plus a
    0.3 px shift reads as scale 0.002 (to 1e-12) and mean move (0.3, 0); an image with a dot
    unmatched is dropped; a table without the dots' positions is refused."""
    import pandas as pd

    from asal_batch.vision.validation.bloom import bloom_scale_changes

    pos = np.array([[100.0, 50.0], [140.0, 52.0], [141.0, 90.0], [99.0, 91.0], [112.0, 60.0]])
    r = pos - pos.mean(axis=0)
    mv = 0.002 * r + np.array([0.3, 0.0])
    rows = [{"side": "l", "exposure": 1.0, "pose": 0, "dot": j, "x_px": pos[j, 0], "y_px": pos[j, 1],
             "dx_px": mv[j, 0], "dy_px": mv[j, 1]} for j in range(5)]
    rows += [dict(rows[j], pose=1) for j in range(4)]  # pose 1: dot 4 unmatched
    sc = bloom_scale_changes(pd.DataFrame(rows))
    assert len(sc) == 1 and sc["pose"].iloc[0] == 0, sc
    assert abs(sc["scale"].iloc[0] - 0.002) < 1e-12, sc
    assert abs(sc["dx_px"].iloc[0] - 0.3) < 1e-12 and abs(sc["dy_px"].iloc[0]) < 1e-12, sc
    with pytest.raises(ValueError, match="x_px"):
        bloom_scale_changes(pd.DataFrame(rows).drop(columns=["x_px"]))


def test_bloom_common_modes_summarise_the_probe_per_band():
    """bloom.bloom_common_modes on made-up probe rows: images whose dots all grow by 0.1 % and
    shift by (0.02, 0.04) px in the first band, and by three times that in the second, give the
    radial move 0.001 x the dots' RMS radius, x 0.02, y 0.04 and second-band gains of 3 (to 1e-9);
    rows with no first-band image are refused."""
    import pandas as pd

    from asal_batch.vision.validation.bloom import bloom_common_modes

    pos = np.array([[100.0, 50.0], [140.0, 52.0], [141.0, 90.0], [99.0, 91.0], [112.0, 60.0]])
    r = pos - pos.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    rows = []
    for e, k in ((0.98, 1.0), (1.02, 1.0), (1.1, 3.0)):
        for pose in range(3):
            mv = k * (0.001 * r + np.array([0.02, 0.04]))
            rows += [{"side": "r", "exposure": e, "pose": pose, "dot": j, "x_px": pos[j, 0], "y_px": pos[j, 1],
                      "dx_px": mv[j, 0], "dy_px": mv[j, 1]} for j in range(5)]
    out = bloom_common_modes(pd.DataFrame(rows))
    assert abs(out["radial_px"] - 0.001 * radius) < 1e-9, out
    assert abs(out["x_px"] - 0.02) < 1e-9 and abs(out["y_px"] - 0.04) < 1e-9, out
    for ax in ("radial", "x", "y"):
        assert abs(out[f"second_gain_{ax}"] - 3.0) < 1e-9, out
    assert out["n_first"] == 6 and out["n_second"] == 3, out
    with pytest.raises(ValueError, match="no probe image"):
        bloom_common_modes(pd.DataFrame([row for row in rows if row["exposure"] == 1.1]))
