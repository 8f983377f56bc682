"""Offscreen rendering of the end-effector cameras (single-environment MuJoCo path).

Headless machines render through EGL (Mesa llvmpipe on a CPU-only machine): the
module sets ``MUJOCO_GL=egl`` unless the user chose a backend already.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from asal_batch import constants as C  # noqa: E402

CAMERAS = ("cam_l", "cam_r")


class housing_lights:
    """Context manager: only one camera housing's lights on while its camera renders.

    MuJoCo's renderer shades with at most 8 lights (the headlight included); the
    scene has five per housing, so rendering with all ten on silently dropped three
    of the right housing's and its target came out half as bright. The other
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
    import mujoco

    out = {}
    with mujoco.Renderer(model, height, width) as renderer:
        opt = mujoco.MjvOption()
        # Sites, collision proxies and the like (group 3) are not part of the picture.
        opt.geomgroup[3] = 0
        opt.sitegroup[:] = 0
        for cam in cameras:
            with housing_lights(model, cam):
                renderer.update_scene(data, camera=cam, scene_option=opt)
                out[cam] = renderer.render().copy()
    return out


def camera_pose(model, data, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and OpenCV-convention axes (columns: right, down, forward)."""
    import mujoco

    from asal_batch.sensing.camera import rotation_from_mujoco

    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    return data.cam_xpos[cid].copy(), np.asarray(rotation_from_mujoco(data.cam_xmat[cid]), dtype=float)


def project(points: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, fovy_deg: float,
            width: int = C.IMAGE_WIDTH_PX, height: int = C.IMAGE_HEIGHT_PX) -> np.ndarray:
    """Pinhole projection of world points into a MuJoCo camera image [px].

    MuJoCo's ``fovy`` is vertical and its principal point is ((W-1)/2, (H-1)/2).
    """
    p = (np.asarray(points) - cam_pos) @ cam_rot
    f = (height / 2.0) / np.tan(np.radians(fovy_deg) / 2.0)
    u = f * p[..., 0] / p[..., 2] + (width - 1) / 2.0
    v = f * p[..., 1] / p[..., 2] + (height - 1) / 2.0
    return np.stack([u, v], axis=-1)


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
    import mujoco

    from asal_batch.scene import build_install_scene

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
        gid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM,
                                 f"node_{truss.node_names[node]}_rec{ins.strut}_dot{j}")
               for j in range(len(C.TARGET_DOTS_IN))]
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
                    height: int = C.IMAGE_HEIGHT_PX, cameras=CAMERAS) -> dict[str, np.ndarray]:
    """Render linear RGB radiance (H, W, 3 float32) that may exceed the 8-bit white.

    MuJoCo clamps shading at 1.0 (255), which hides how far a saturated dot is
    over-exposed -- the quantity that sets how far a CCD blooms
    (:mod:`asal_batch.sensing.ccd`). Shading is linear in the light colours
    (no material here emits), so the frame is rendered twice, bracketed like
    an HDR exposure: once as is, and once with every light (and the headlight)
    dimmed by ``headroom``; clipped pixels of the first take the second's value
    times ``headroom``. The model's lights are restored afterwards.

    Args:
        model: Compiled ``mujoco.MjModel``.
        data: Its ``mujoco.MjData`` after ``mj_forward``.
        headroom: Largest representable radiance, in units of the 8-bit white.
        width: Image width [px].
        height: Image height [px].
        cameras: Camera names.

    Returns:
        ``{camera: radiance}``, 1.0 = what an unclamped render shows as 255.
    """
    if not headroom >= 1.0:
        raise ValueError(f"headroom must be >= 1, got {headroom!r}")
    normal = render_cameras(model, data, width, height, cameras)
    with dimmed_lights(model, headroom):
        dim = render_cameras(model, data, width, height, cameras)
    return {cam: merge_bracket(normal[cam], dim[cam], headroom) for cam in cameras}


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


def merge_bracket(normal: np.ndarray, dim: np.ndarray | None, headroom: float) -> np.ndarray:
    """Radiance from a normal 8-bit take and one dimmed by ``headroom`` (None: nothing clipped)."""
    lo = normal.astype(np.float32) / 255.0
    if dim is None:
        return lo
    # A channel at (or next to) 255 may be clamped: take the dimmed render there.
    return np.where(normal >= 254, dim.astype(np.float32) * (headroom / 255.0), lo)


def bracketed_radiance(shoot, model, headroom: float = 16.0) -> np.ndarray:
    """Radiance of one camera from a render function, the dimmed take only if the first clips.

    Args:
        shoot: Callable returning the camera's (H, W, 3) uint8 render at the model's lights.
        model: The model whose lights :class:`dimmed_lights` dims.
        headroom: Largest representable radiance, in units of the 8-bit white.

    Returns:
        (H, W, 3) float32 radiance, 1.0 = 8-bit white.
    """
    normal = shoot()
    if not (normal >= 254).any():
        return merge_bracket(normal, None, headroom)
    with dimmed_lights(model, headroom):
        dim = shoot()
    return merge_bracket(normal, dim, headroom)


# ---------------------------------------------------------------------------
# Target geometry and lights of a compiled install scene (validation and vision sensor)
# ---------------------------------------------------------------------------
def target_geoms(model, node_name: str, strut: int) -> tuple[list[int], int]:
    """Geom ids of a receptacle target's dots (``TARGET_DOTS_IN`` order) and of its mask.

    Args:
        model: Compiled ``mujoco.MjModel`` of an install scene (:mod:`asal_batch.scene`).
        node_name: The node's name (``truss.node_names[node]``).
        strut: The strut whose receptacle carries the target.

    Returns:
        ``(dot_ids, mask_id)``; ids are -1 where the scene has no such geom.
    """
    import mujoco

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


def scale_lights(model, base, intensity: float, ids=None) -> None:
    """Set lights to ``intensity`` times their built colours (the housing's relative intensity, paper §7).

    Args:
        model: Compiled model.
        base: ``(diffuse, specular, ambient)`` copies of the model's light arrays as built.
        intensity: Relative intensity (1.0 = as built).
        ids: Light ids to set; None: all.
    """
    sel = slice(None) if ids is None else np.asarray(list(ids), int)
    for arr, b in zip((model.light_diffuse, model.light_specular, model.light_ambient), base):
        arr[sel] = b[sel] * intensity
