"""Offscreen rendering of the end-effector cameras (single-environment MuJoCo path).

Headless machines render through EGL (Mesa llvmpipe on a CPU-only machine):
importing :mod:`asal_batch` sets ``MUJOCO_GL=egl`` there unless the user chose a
backend already. OpenCV is imported only in the functions that draw or merge
images.
"""

from __future__ import annotations

import mujoco
import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.vision.projection import project_world
from asal_batch.vision.scene import build_install_scene

CAMERAS = ("cam_l", "cam_r")


def picture_option():
    """``mujoco.MjvOption`` of a camera picture: sites and collision proxies (geom group 3) hidden."""
    opt = mujoco.MjvOption()
    opt.geomgroup[3] = 0
    opt.sitegroup[:] = 0
    return opt


#: Supersampling of the radiance renders (validation shooter, vision sensor,
#: :func:`render_radiance`): each image pixel is the mean of an ``s x s``
#: block of rendered pixels. A CCD pixel integrates the light over its area;
#: the renderer's 4x multisampling resolves a dot's edge pixel to quarters of
#: coverage only, and those steps move a dot's centroid with its sub-pixel
#: position, a render error no camera has. choice: 1. On perfect targets of
#: the 12 mm lens, a block of 2 cuts the pipeline's error spread by a quarter
#: to a half per axis at 5.75 and 7.5 in when the fitted take and the centroid
#: window (below, and ``PipelineParams.centroid_window_px``) are off; with
#: them on, it nearly doubles the render time of the full validation grid and
#: its calibration meets fewer of the held-out spread checks (39/41/39 of 45
#: against 45/43/45 at 1, both at spread weight 30).
SUPERSAMPLE = 1
#: Bracketed renders take a third, *fitted* take (:func:`bracketed_radiance`):
#: the two-take bracket quantises an over-white dot to 16/255 = 6 % terraces
#: whose edges jump with the pose. choice: True (the shipped calibration,
#: ``studies/validation_images.csv.gz``, is rendered with it).
FITTED_TAKE = True


def offscreen_renderer(model, width: int = C.IMAGE_WIDTH_PX, height: int = C.IMAGE_HEIGHT_PX,
                       supersample: int | None = None):
    """A ``mujoco.Renderer`` at ``supersample`` times the image size.

    The model's offscreen buffer is grown to fit when needed.

    Args:
        model: Compiled ``mujoco.MjModel``.
        width: Image width [px].
        height: Image height [px].
        supersample: Block size (:data:`SUPERSAMPLE` if None).

    Returns:
        The renderer; :func:`downsample` brings its frames to the image size.

    Raises:
        ValueError: For a supersample below 1.
    """
    ss = SUPERSAMPLE if supersample is None else int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    g = model.vis.global_
    g.offwidth, g.offheight = max(int(g.offwidth), width * ss), max(int(g.offheight), height * ss)
    return mujoco.Renderer(model, height * ss, width * ss)


def downsample(frame: np.ndarray, supersample: int) -> np.ndarray:
    """Mean over ``supersample x supersample`` pixel blocks of an (sH, sW, ...) array (float32).

    The block of image pixel (i, j) is rows ``s i .. s i + s - 1``: with a
    vertical ``fovy`` the supersampled camera has the same intrinsics, and its
    principal point ``((sW - 1) / 2, (sH - 1) / 2)`` maps to ``((W - 1) / 2, (H - 1) / 2)``.
    """
    a = np.asarray(frame, dtype=np.float32)
    s = int(supersample)
    if s == 1:
        return a
    h, w = a.shape[0] // s, a.shape[1] // s
    return a.reshape(h, s, w, s, *a.shape[2:]).mean(axis=(1, 3))


class housing_lights:
    """Context manager: only one camera housing's lights on while its camera renders.

    MuJoCo's renderer shades with at most 8 lights (the headlight included); the
    scene has five per housing, so with all ten on the renderer would drop three
    of the right housing's and its target would come out half as bright. The other
    housing's lamps, 1.86 m away (the cameras sit at +/-0.93 m on the end
    effector) and aimed past the target, add nothing to a
    camera's own picture, so each camera is rendered with its own housing lit.

    Args:
        model: Compiled ``mujoco.MjModel`` with lights named ``light_<side><k>``.
        camera: Camera name ending in ``_l`` or ``_r``; other names change nothing.
    """

    def __init__(self, model, camera: str):
        self.model = model
        side = camera[-1] if camera[-2:] in ("_l", "_r") else None
        other = {"l": "r", "r": "l"}.get(side)
        self.off = [] if other is None else [
            i for i in range(model.nlight) if (model.light(i).name or "").startswith(f"light_{other}")]

    def __enter__(self):
        self.saved = self.model.light_active.copy()
        self.model.light_active[self.off] = 0
        return self

    def __exit__(self, *exc):
        self.model.light_active[:] = self.saved
        return False


def render_cameras(model, data, width: int = C.IMAGE_WIDTH_PX, height: int = C.IMAGE_HEIGHT_PX,
                   cameras=CAMERAS) -> dict[str, np.ndarray]:
    """Render RGB images (H, W, 3 uint8) of the named cameras at the current state.

    Each camera is rendered with its own housing's lights only (:class:`housing_lights`).
    """
    out = {}
    with mujoco.Renderer(model, height, width) as renderer:
        opt = picture_option()
        for cam in cameras:
            with housing_lights(model, cam):
                renderer.update_scene(data, camera=cam, scene_option=opt)
                out[cam] = renderer.render().copy()
    return out


def camera_pose(model, data, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and OpenCV-convention axes (columns: right, down, forward)."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    return data.cam_xpos[cid].copy(), np.asarray(N.rotation_from_mujoco(data.cam_xmat[cid]), dtype=float)


def project(points: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, fovy_deg: float,
            width: int = C.IMAGE_WIDTH_PX, height: int = C.IMAGE_HEIGHT_PX) -> np.ndarray:
    """Pinhole projection of world points into a MuJoCo camera image [px].

    MuJoCo's ``fovy`` is vertical and its principal point is ((W-1)/2, (H-1)/2);
    the projection is the camera model's (:func:`asal_batch.vision.projection.project_world`).

    Args:
        points: World points (..., 3) [m].
        cam_pos: Camera position (3,) [m].
        cam_rot: Camera axes (3, 3), columns in the OpenCV convention (:func:`camera_pose`).
        fovy_deg: Vertical field of view [deg].
        width: Image width [px].
        height: Image height [px].

    Returns:
        Pixel coordinates (..., 2), ``(column, row)``.
    """
    f = (height / 2.0) / np.tan(np.radians(fovy_deg) / 2.0)
    intr = N.CameraIntrinsics(f_px=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=float(width),
                              height=float(height))
    return project_world(points, cam_pos, cam_rot, intr)[0]


def bright_blobs(image: np.ndarray, threshold: int = 128, min_area: int = 4) -> np.ndarray:
    """Centroids (n, 2) [px] of bright blobs in an RGB image (intensity weighted)."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    _, mask = cv2.threshold(gray, threshold, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    cents = []
    w = gray.astype(float)
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < min_area:
            continue
        ys, xs = np.nonzero(labels == k)
        wk = w[ys, xs]
        cents.append([np.sum(xs * wk) / wk.sum(), np.sum(ys * wk) / wk.sum()])
    return np.array(cents).reshape(-1, 2)


def render_vap_view(plan, install_number: int, out_path: str | None = None, lens: str = C.DEFAULT_LENS,
                    gravity_scale: float = 1.0, light_intensity: float = 1.0) -> dict:
    """Render both end-effector cameras from the nominal VAP of an install.

    Args:
        plan: The resolved :class:`~asal_batch.truss.script.AssemblyPlan`.
        install_number: Install number (1-based).
        out_path: PNG to write, left camera beside right camera; None writes nothing.
        lens: ``"12mm"`` or ``"6mm"``.
        gravity_scale: Deflection scale of the scene.
        light_intensity: Housing light intensity (1.0 suits 12 in).

    Returns:
        Dict with the images per camera, the projected dot positions of each
        camera's own target (``expected``, (5, 2) px per camera, None for a camera
        with no receptacle at its end) and the output path.
    """
    scene = build_install_scene(plan, install_number, gravity_scale=gravity_scale, lens=lens,
                                light_intensity=light_intensity)
    model, data = scene.compile()
    images = render_cameras(model, data)
    truss = plan.truss
    ins = scene.install
    expected = {}
    for side, cam in (("l", "cam_l"), ("r", "cam_r")):
        node = scene.receptacle_sides.get(side)
        if node is None:
            expected[cam] = None
            continue
        # Where the compiled scene put the dots (deflected node, sagged movable arc).
        gid, _ = target_geoms(model, truss.node_names[node], ins.strut)
        dots_local = data.geom_xpos[gid].copy()
        pos, rot = camera_pose(model, data, cam)
        expected[cam] = project(dots_local, pos, rot, C.fovy_deg(lens))
    if out_path is not None:
        import cv2

        both = np.concatenate([images["cam_l"], np.full((C.IMAGE_HEIGHT_PX, 8, 3), 255, np.uint8),
                               images["cam_r"]], axis=1)
        cv2.putText(both, f"install {install_number} {ins.name} ({ins.scenario.value}) left camera",
                    (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1, cv2.LINE_AA)
        cv2.putText(both, "right camera", (C.IMAGE_WIDTH_PX + 16, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 0), 1, cv2.LINE_AA)
        if not cv2.imwrite(str(out_path), cv2.cvtColor(both, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {out_path}")
    return {"images": images, "expected": expected, "path": out_path, "scene": scene}


def render_radiance(model, data, headroom: float = 16.0, width: int = C.IMAGE_WIDTH_PX,
                    height: int = C.IMAGE_HEIGHT_PX, cameras=CAMERAS,
                    supersample: int | None = None, fitted: bool | None = None) -> dict[str, np.ndarray]:
    """Render linear RGB radiance (H, W, 3 float32) that may exceed the 8-bit white.

    MuJoCo clamps shading at 1.0 (255), which hides how far a saturated dot is
    over-exposed -- the quantity that sets how far a CCD blooms
    (:mod:`asal_batch.vision.ccd`). Shading is linear in the light colours
    (no material here emits), so the frame is rendered twice, bracketed like
    an HDR exposure (:func:`bracketed_radiance`): as is, and where that clips
    with every light (and the headlight) dimmed, clipped pixels taking a
    dimmed take's value times its dimming. The model's lights are restored
    afterwards.

    Args:
        model: Compiled ``mujoco.MjModel``.
        data: Its ``mujoco.MjData`` after ``mj_forward``.
        headroom: Largest representable radiance, in units of the 8-bit white.
        width: Image width [px].
        height: Image height [px].
        cameras: Camera names.
        supersample: Render block per image pixel (:data:`SUPERSAMPLE` if None).
        fitted: Fitted third take (:data:`FITTED_TAKE` if None).

    Returns:
        ``{camera: radiance}``, 1.0 = what an unclamped render shows as 255.
    """
    if not headroom >= 1.0:
        raise ValueError(f"headroom must be >= 1, got {headroom!r}")
    out = {}
    ss = SUPERSAMPLE if supersample is None else int(supersample)
    with offscreen_renderer(model, width, height, ss) as renderer:
        opt = picture_option()

        def shoot(cam):
            with housing_lights(model, cam):
                renderer.update_scene(data, camera=cam, scene_option=opt)
                return renderer.render().copy()

        for cam in cameras:
            out[cam] = bracketed_radiance(lambda c=cam: shoot(c), model, headroom, ss, fitted)
    return out


class dimmed_lights:
    """Context manager: every light and the headlight dimmed by ``headroom``, restored after.

    The second take of a bracketed render (:func:`render_radiance`).
    """

    def __init__(self, model, headroom: float):
        self.model, self.headroom = model, float(headroom)

    def __enter__(self):
        m, h = self.model, self.headroom
        hl = m.vis.headlight
        self.saved = [m.light_diffuse.copy(), m.light_specular.copy(), m.light_ambient.copy(),
                      np.array(hl.diffuse), np.array(hl.specular), np.array(hl.ambient)]
        m.light_diffuse[:] = self.saved[0] / h
        m.light_specular[:] = self.saved[1] / h
        m.light_ambient[:] = self.saved[2] / h
        hl.diffuse, hl.specular, hl.ambient = self.saved[3] / h, self.saved[4] / h, self.saved[5] / h
        return self

    def __exit__(self, *exc):
        m, hl = self.model, self.model.vis.headlight
        m.light_diffuse[:], m.light_specular[:], m.light_ambient[:] = self.saved[:3]
        hl.diffuse, hl.specular, hl.ambient = self.saved[3], self.saved[4], self.saved[5]
        return False


#: 8-bit level from which a take's pixel counts as clipped (the renderer
#: clamps at 255; 254 leaves a level for rounding).
CLIP_DN = 254
#: Dimming of the fitted take over the dimmed take's bound on the peak
#: radiance. choice: 1.02, a 2 % margin so that the fitted take does not clip.
FITTED_TAKE_MARGIN = 1.02


def bracketed_radiance(shoot, model, headroom: float = 16.0, supersample: int = 1,
                       fitted: bool | None = None) -> np.ndarray:
    """Radiance of one camera from a render function, bracketed like an HDR exposure.

    1. The take as lit. Nothing clipped: that is the radiance.
    2. Else a take with every light dimmed by ``headroom``: it bounds the
       peak radiance ``p`` to one of its 8-bit levels (``headroom / 255``).
    3. Then, if that take did not clip, a *fitted* take dimmed by
       ``p * FITTED_TAKE_MARGIN``: its 8-bit levels are ``p / 255`` apart.

    Without the fitted take (``fitted`` False, the two-take bracket) the
    pixels at 255 of the first take take the ``headroom`` take's value and
    the rest the first take's.

    Why the fitted take: the ``headroom`` take alone quantises a saturated
    dot's radiance to ``headroom / 255`` (6 % of white at 16), which turns the
    smooth fall-off of the light over a dot into flat terraces whose edges
    jump with the pose -- a centroid error of a tenth of a pixel that no
    camera has. Each pixel takes the least-dimmed take in which neither it
    nor any of its 8 neighbours clipped: an edge pixel of a saturated dot is
    antialiased from samples that were clamped before the resolve, so its
    value in a clipped take is too low even though the pixel itself is not
    at 255.

    Args:
        shoot: Callable returning the camera's (H, W, 3) uint8 render at the model's lights.
        model: The model whose lights :class:`dimmed_lights` dims.
        headroom: Dimming of the second take: the largest representable
            radiance, in units of the 8-bit white.
        supersample: Block size of ``shoot``'s frames (:func:`offscreen_renderer`):
            the takes are merged at their own size, then downsampled (:func:`downsample`).
        fitted: Take the fitted third take (:data:`FITTED_TAKE` if None).

    Returns:
        (H, W, 3) float32 radiance, 1.0 = 8-bit white.
    """
    return downsample(_bracket(shoot, model, headroom, FITTED_TAKE if fitted is None else bool(fitted)),
                      supersample)


def _bracket(shoot, model, headroom: float, fitted: bool) -> np.ndarray:
    normal = shoot()
    if not (normal >= CLIP_DN).any():
        return merge_takes([(normal, 1.0)])
    with dimmed_lights(model, headroom):
        dim = shoot()
    if not fitted:
        lo = normal.astype(np.float32) / 255.0
        return np.where(normal >= CLIP_DN, dim.astype(np.float32) * (headroom / 255.0), lo)
    takes = [(normal, 1.0)]
    if not (dim >= CLIP_DN).any():
        fit = (float(dim.max()) + 1.0) * headroom / 255.0 * FITTED_TAKE_MARGIN
        if 1.0 < fit < headroom:
            with dimmed_lights(model, fit):
                takes.append((shoot(), fit))
    takes.append((dim, float(headroom)))
    return merge_takes(takes)


def merge_takes(takes) -> np.ndarray:
    """Merge bracketed takes into one radiance (see :func:`bracketed_radiance`).

    Args:
        takes: ``[(uint8 (H, W, 3) render, dimming), ...]`` from the least to
            the most dimmed; the last take serves every pixel the others cannot.

    Returns:
        (H, W, 3) float32 radiance, 1.0 = 8-bit white.
    """
    import cv2

    img, h = takes[-1]
    out = img.astype(np.float32) * np.float32(h) / np.float32(255.0)
    todo = np.ones(img.shape[:2], dtype=bool)
    for img, h in takes[:-1]:
        clipped = (np.asarray(img) >= CLIP_DN).any(axis=-1).astype(np.uint8)
        usable = todo & ~cv2.dilate(clipped, np.ones((3, 3), np.uint8)).astype(bool)
        out[usable] = img[usable].astype(np.float32) * np.float32(h) / np.float32(255.0)
        todo &= ~usable
        if not todo.any():
            break
    return out


# ---------------------------------------------------------------------------
# Target geometry and lights of a compiled install scene (validation and vision sensor)
# ---------------------------------------------------------------------------
def target_geoms(model, node_name: str, strut: int) -> tuple[list[int], int]:
    """Geom ids of a receptacle target's dots (``TARGET_DOTS_IN`` order) and of its mask.

    Args:
        model: Compiled ``mujoco.MjModel`` of an install scene (:mod:`asal_batch.vision.scene`).
        node_name: The node's name (``truss.node_names[node]``).
        strut: The strut whose receptacle carries the target.

    Returns:
        ``(dot_ids, mask_id)``; ids are -1 where the scene has no such geom.
    """
    prefix = f"node_{node_name}_rec{strut}"
    dots = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{prefix}_dot{j}")
            for j in range(len(C.TARGET_DOTS_IN))]
    return dots, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{prefix}_mask")


def displace_target(model, data, dot_ids, mask_id: int, geom_pos0: np.ndarray, u: np.ndarray, v: np.ndarray,
                    dot_offsets=None, mask_shift=None) -> None:
    """Put a target's dots and mask where its fabrication put them (paper §3, §7).

    Each dot moves by its own placement error plus the mask's shift, the
    mask by the shift, in the target plane; ``mj_forward`` is left to the
    caller.

    Args:
        model: Compiled model (``geom_pos`` is written).
        data: Its data (the dots' body orientation is read).
        dot_ids: The dots' geom ids (:func:`target_geoms`).
        mask_id: The mask's geom id (-1: none moved).
        geom_pos0: ``model.geom_pos`` as built, (n_geom, 3): every move starts from it.
        u: The target's u axis in the world frame (3,).
        v: Its v axis (3,).
        dot_offsets: (n_dots, 2) placement errors in (u, v) [m]; zeros if None.
        mask_shift: (2,) mask shift in (u, v) [m]; zeros if None.
    """
    ids = list(dot_ids)
    n = len(ids)
    off = np.zeros((n, 2)) if dot_offsets is None else np.asarray(dot_offsets, float).reshape(n, 2)
    shift = np.zeros(2) if mask_shift is None else np.asarray(mask_shift, float).reshape(2)
    u, v = np.asarray(u, float), np.asarray(v, float)
    r_body = data.xmat[model.geom_bodyid[ids[0]]].reshape(3, 3)
    uv = off + shift
    # A world displacement w is R^T w in the body frame (row vectors: w @ R).
    model.geom_pos[ids] = geom_pos0[ids] + (uv[:, :1] * u + uv[:, 1:] * v) @ r_body
    if mask_id >= 0:
        model.geom_pos[mask_id] = geom_pos0[mask_id] + (shift[0] * u + shift[1] * v) @ r_body


def scale_lights(model, base, intensity, ids=None) -> None:
    """Set lights to ``intensity`` times their built colours (the housing's relative intensity, paper §7).

    Args:
        model: Compiled model.
        base: ``(diffuse, specular, ambient)`` copies of the model's light arrays as built.
        intensity: Relative intensity (1.0 = as built): one for all the lights set,
            or one per id of ``ids`` (a failed lamp at 0, paper §6).
        ids: Light ids to set; None: all.
    """
    sel = slice(None) if ids is None else np.asarray(list(ids), int)
    scale = np.asarray(intensity, float)
    scale = scale if scale.ndim == 0 else scale.reshape(-1, 1)
    for arr, b in zip((model.light_diffuse, model.light_specular, model.light_ambient), base):
        arr[sel] = b[sel] * scale


def lamp_intensities(intensity: float, lamps=None) -> np.ndarray:
    """Per-lamp intensities of both housings: the image's intensity times each lamp's output.

    Args:
        intensity: The housing's relative intensity of the image.
        lamps: (2, LIGHTS_PER_HOUSING) lamp outputs (1 working, 0 failed, paper §6),
            ``light_{side}{k}`` order; None: all working.

    Returns:
        (2 * LIGHTS_PER_HOUSING,) intensities, left housing first, for :func:`scale_lights`.
    """
    on = np.ones((2, C.LIGHTS_PER_HOUSING)) if lamps is None else np.asarray(lamps, float)
    return (float(intensity) * on).reshape(-1)
