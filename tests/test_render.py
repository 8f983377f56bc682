"""End-effector camera renders from the VAP, checked on the images themselves."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.vision.render import bright_blobs, camera_pose, project, render_cameras, render_vap_view
from asal_batch.vision.scene import build_install_scene

#: A dot counts as seen when a bright blob's centroid lies this close to its projection [px].
MATCH_PX = 1.5
THRESHOLD = 100


def _own_target_dots(scene, model, data, side):
    ins = scene.install
    node = scene.receptacle_sides[side]
    names = [f"node_{scene_truss_name(scene, node)}_rec{ins.strut}_dot{j}" for j in range(len(C.TARGET_DOTS_IN))]
    gid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
    pos, rot = camera_pose(model, data, f"cam_{side}")
    return project(data.geom_xpos[gid], pos, rot, C.fovy_deg(scene.lens))


def scene_truss_name(scene, node):
    from asal_batch.truss.geometry import default_truss

    return default_truss().node_names[node]


def _seen(image, expected):
    blobs = bright_blobs(image, THRESHOLD)
    if len(blobs) == 0:
        return np.zeros(len(expected), bool), blobs
    d = np.linalg.norm(expected[:, None] - blobs[None], axis=-1)
    return d.min(axis=1) <= MATCH_PX, blobs


@pytest.fixture(scope="module")
def vap5(plan, tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "vap5.png"
    return render_vap_view(plan, 5, str(out)), out


def test_install5_vap_frame_shows_both_targets(vap5):
    result, out = vap5
    assert out.is_file() and out.stat().st_size > 10_000
    for cam in ("cam_l", "cam_r"):
        expected = result["expected"][cam]
        assert expected is not None
        inside = (expected[:, 0] > 0) & (expected[:, 0] < C.IMAGE_WIDTH_PX) & \
                 (expected[:, 1] > 0) & (expected[:, 1] < C.IMAGE_HEIGHT_PX)
        assert inside.all(), f"{cam}: target not in the field of view"
        seen, blobs = _seen(result["images"][cam], expected)
        assert seen.all(), f"{cam}: dots {np.nonzero(~seen)[0]} of its target not found in the image"
        # Five distinct blobs, one per dot (no two dots merged into one blob).
        d = np.linalg.norm(expected[:, None] - blobs[None], axis=-1)
        assert len(set(d.argmin(axis=1))) == len(C.TARGET_DOTS_IN)


def test_dark_frame_shows_no_target(plan):
    """The check above can fail: with the housing lights off no dot is found."""
    result = render_vap_view(plan, 5, None, light_intensity=0.0)
    for cam in ("cam_l", "cam_r"):
        seen, _ = _seen(result["images"][cam], result["expected"][cam])
        assert not seen.any()


def test_every_install_vap_view_shows_its_targets(plan):
    """From the nominal VAP, each camera with a receptacle at its end sees all its
    target's dots: the approach elevation (constants.APPROACH_ELEVATION_DEG) keeps
    the nodes' other receptacles out of the line of sight (paper §8: at least one
    target was always acquired from the VAP). Shadows off for speed."""
    missing = []
    for ins in plan.installs:
        scene = build_install_scene(plan, ins.number)
        model, data = scene.compile()
        model.light_castshadow[:] = 0
        images = render_cameras(model, data)
        for side in scene.receptacle_sides:
            expected = _own_target_dots(scene, model, data, side)
            seen, _ = _seen(images[f"cam_{side}"], expected)
            if not seen.all():
                missing.append((ins.number, side, int(seen.sum())))
    assert not missing, f"(install, camera, dots seen) with hidden dots: {missing}"


def test_cli_render_writes_png(plan, tmp_path):
    from asal_batch import cli

    out = tmp_path / "v.png"
    assert cli.main(["truss", "--render", "8", "--out", str(out)]) == 0
    assert out.is_file() and out.stat().st_size > 10_000



def test_supersampled_render_keeps_the_camera(plan):
    """A 2x2-supersampled radiance puts install 5's dots where the plain render does.

    Each image pixel is a block of the 2x render (render.downsample); a block
    misplaced by one rendered pixel would move every dot by half an image
    pixel. Tolerance: 0.1 px per dot (the plain render's 4x multisampling
    alone moves a centroid by ~0.02 px).
    """
    from asal_batch.vision.render import render_radiance

    scene = build_install_scene(plan, 5)
    model, data = scene.compile()
    for cam in ("cam_l", "cam_r"):
        dots = {}
        for ss in (1, 2):
            rad = render_radiance(model, data, cameras=(cam,), supersample=ss)[cam]
            img = np.clip(np.rint(rad * 255.0), 0, 255).astype(np.uint8)
            expected = _own_target_dots(scene, model, data, cam[-1])
            blobs = bright_blobs(img, THRESHOLD)
            d = np.linalg.norm(expected[:, None] - blobs[None], axis=-1)
            assert (d.min(axis=1) <= MATCH_PX).all(), f"{cam} x{ss}: a dot of its target not found"
            dots[ss] = blobs[d.argmin(axis=1)]
        shift = np.abs(dots[2] - dots[1]).max()
        assert shift < 0.1, f"{cam}: supersampled dots {shift:.3f} px from the plain render's"


def test_downsample_averages_blocks():
    """Image pixel (i, j) is the mean of rendered rows 2i..2i+1, columns 2j..2j+1."""
    from asal_batch.vision.render import downsample

    hi = np.arange(4 * 6 * 3, dtype=np.float32).reshape(4, 6, 3)
    lo = downsample(hi, 2)
    assert lo.shape == (2, 3, 3)
    np.testing.assert_allclose(lo[1, 2], hi[2:4, 4:6].mean(axis=(0, 1)))
    assert np.array_equal(downsample(hi, 1), hi)
