"""Rendering install 5 for the validation: the shooter, its image rows and the rendering loop.

:class:`InstallShooter` renders the end-effector cameras of one install with
MuJoCo (the camera pose, the housing lights and the target's fabricated dots
set in the compiled model between shots); :func:`make_shooter` is the cached
helper the pipeline tests use. :func:`render_images` renders every cell of a
grid (:mod:`asal_batch.vision.validation.grid`), exposes each image through
the CCD model (:mod:`asal_batch.vision.ccd`: saturation, blooming, noise) and
runs the OpenCV pose pipeline (:mod:`asal_batch.vision.pipeline`) on it, one
table row per image. Frames and units: errors are in the camera frame
(OpenCV axes: x right, y down, z forward = range) and reported in inches;
the tables keep SI.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Sequence

import mujoco
import numpy as np
import pandas as pd
from tqdm import tqdm

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.truss.script import load_plan
from asal_batch.vision import ccd
from asal_batch.vision import pipeline as P
from asal_batch.vision import render as R
from asal_batch.vision.scene import build_install_scene
from asal_batch.vision.validation.criteria import AXES
from asal_batch.vision.validation.grid import DEFAULT_INSTALL, Cell, perturbed_pose, pose_perturbation


class InstallShooter:
    """Renders the end-effector cameras of one install scene, compiled once.

    The wrist (a mocap body) is moved, the housing lights are rescaled and the
    target dots are displaced in the compiled model between shots, so one
    ``mujoco.Renderer`` serves every image of a lens. Shadows are off by
    default (speed; the shadow bias is the statistical model's business and
    the dots, proud of the mask, cast none that move their centroids).

    Args:
        plan: The resolved assembly plan.
        install: Install number (1-based); the default 5 (B1-T0) is a
            two-receptacle install whose left camera also sees a second target
            of its node (paper §7) and whose right camera sees its own only.
        lens: ``"12mm"`` or ``"6mm"``.
        shadows: Let the housing lights cast shadows (about 4x slower).
        supersample: Render block per image pixel
            (:data:`asal_batch.vision.render.SUPERSAMPLE` if None).
        fitted_take: Bracket over-white frames with the fitted third take
            (:data:`asal_batch.vision.render.FITTED_TAKE` if None).
    """

    def __init__(self, plan, install: int = DEFAULT_INSTALL, lens: str = C.DEFAULT_LENS,
                 shadows: bool = False, supersample: int | None = None, fitted_take: bool | None = None):
        self.plan = plan
        self.supersample = R.SUPERSAMPLE if supersample is None else int(supersample)
        self.fitted_take = R.FITTED_TAKE if fitted_take is None else bool(fitted_take)
        self.install = int(install)
        self.lens = lens
        self.scene = build_install_scene(plan, self.install, lens=lens)
        self.model, self.data = self.scene.compile()
        if not shadows:
            self.model.light_castshadow[:] = 0
        m = self.model
        # The scene was built at intensity 1.0: the lights scale linearly from there.
        self._light0 = (m.light_diffuse.copy(), m.light_specular.copy(), m.light_ambient.copy())
        self._renderer = None
        self._opt = R.picture_option()
        self._wrist_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wrist")])
        self._wrist_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wrist")
        truss = plan.truss
        strut = self.scene.install.strut
        self.sides = dict(self.scene.receptacle_sides)  # "l"/"r" -> node id
        self._dots: dict[str, list[int]] = {}
        self._mask: dict[str, int] = {}
        self._geom_pos0 = m.geom_pos.copy()
        for side, node in self.sides.items():
            self._dots[side], self._mask[side] = R.target_geoms(m, truss.node_names[node], strut)
        self.intensity = 1.0
        # Nominal (unfabricated) target frames; the nodes do not move with the wrist.
        self._frames = {side: _frame_from_dots(self.data.geom_xpos[ids].copy()) for side, ids in self._dots.items()}

    # -- state ------------------------------------------------------------------
    def tool_pose(self, range_in: float) -> np.ndarray:
        """Nominal aimed tool pose (4x4, install frame) at a range [in] (paper §5.1)."""
        truss = self.plan.truss
        strut = self.scene.install.strut
        return truss.local_pose(strut, truss.tool_pose(strut, range_in, aim=True))

    def set_pose(self, pose: np.ndarray) -> None:
        """Put the wrist (tool frame) at a 4x4 pose in the install frame."""
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(pose[:3, :3], dtype=float).reshape(-1))
        self.data.mocap_pos[self._wrist_mocap] = pose[:3, 3]
        self.data.mocap_quat[self._wrist_mocap] = q
        mujoco.mj_forward(self.model, self.data)

    def set_intensity(self, intensity: float) -> None:
        """Relative housing light intensity (1.0 = the fixed level suiting 12 in, paper §7)."""
        if not (np.isfinite(intensity) and intensity >= 0):
            raise ValueError(f"intensity must be >= 0, got {intensity!r}")
        R.scale_lights(self.model, self._light0, intensity)
        self.intensity = float(intensity)

    def target_frame(self, side: str) -> dict[str, np.ndarray]:
        """Nominal (unfabricated) target frame of a side in the install frame.

        Read from the compiled dots as the scene placed them (deflected node,
        sagged movable receptacle), before any fabrication offset.

        Returns:
            Dict with ``centre`` (3,), ``u``, ``v``, ``normal`` (3,) and
            ``dots`` (5, 3) [m].
        """
        return self._frames[side]

    def set_fabrication(self, side: str, dot_offsets: np.ndarray | None = None,
                        mask_shift: np.ndarray | None = None) -> None:
        """Displace a target's dots in the model (paper §3, §7 fabrication errors).

        Args:
            side: ``"l"`` or ``"r"``.
            dot_offsets: (5, 2) per-dot offsets in the target's (u, v) [m]
                (dot-location errors of the hand-laid tape); zeros if None.
            mask_shift: (2,) shift of the whole laminated mask in (u, v) [m]:
                the dots (holes) and the mask move together; zeros if None.
        """
        fr = self._frames[side]
        R.displace_target(self.model, self.data, self._dots[side], self._mask[side], self._geom_pos0, fr["u"],
                        fr["v"], dot_offsets, mask_shift)
        mujoco.mj_forward(self.model, self.data)

    def camera(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Camera optical centre and OpenCV axes (columns) in the install frame."""
        return R.camera_pose(self.model, self.data, f"cam_{side}")

    def expected(self, side: str, cam_pos: np.ndarray, cam_rot: np.ndarray) -> list:
        """Database expectations of every receptacle of a side's node (undeflected).

        Args:
            side: ``"l"`` or ``"r"``.
            cam_pos: Camera position the system believes it has [m].
            cam_rot: Its believed orientation (columns = OpenCV axes).

        Returns:
            List of :class:`~asal_batch.vision.pipeline.ExpectedTarget`, the
            own receptacle named ``"own"``.
        """

        truss = self.plan.truss
        strut = self.scene.install.strut
        node = self.sides[side]
        wrist = self.data.xpos[self._wrist_body]
        out = []
        for s in truss.struts_at(node):
            rec = truss.receptacle(s, node)
            centre = self.scene.to_local(rec.target_centre)
            out.append(P.expected_from_world(
                self.scene.to_local(rec.target_dots()), cam_pos, cam_rot, self.lens,
                midpoint_distance=float(np.linalg.norm(centre - wrist)),
                name="own" if s == strut else f"{truss.node_names[node]}/{s}"))
        return out

    def dots_camera(self, side: str) -> np.ndarray:
        """Rendered (fabricated) dot centres of a side's target in its camera frame (5, 3) [m]."""
        pos, rot = self.camera(side)
        return (self.data.geom_xpos[self._dots[side]] - pos) @ rot

    # -- rendering --------------------------------------------------------------
    def _render(self, cam: str) -> np.ndarray:
        """One take of a camera with only its housing's lights on (the renderer is made on first use)."""
        if self._renderer is None:
            self._renderer = R.offscreen_renderer(self.model, supersample=self.supersample)
        with R.housing_lights(self.model, cam):
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._opt)
            return self._renderer.render().copy()

    def radiance(self, side: str, headroom: float = 16.0, fitted: bool | None = None) -> np.ndarray:
        """Linear radiance (H, W, 3) of a camera, values above 8-bit white kept.

        As :func:`asal_batch.vision.render.render_radiance` (:func:`asal_batch.vision.render.bracketed_radiance`:
        dimmed takes only when some pixel clipped), with a persistent renderer.
        """
        return R.bracketed_radiance(lambda: self._render(f"cam_{side}"), self.model, headroom, self.supersample,
                                  self.fitted_take if fitted is None else fitted)

    def close(self) -> None:
        """Free the renderer (its GL context)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _frame_from_dots(dots: np.ndarray) -> dict[str, np.ndarray]:
    """Target frame from its five dot centres (TARGET_DOTS_IN order)."""
    dots = np.asarray(dots, dtype=float)
    centre = dots[:4].mean(axis=0)  # the corners are symmetric about the target centre
    u = (dots[1] - dots[0]) + (dots[2] - dots[3])
    u = u / np.linalg.norm(u)
    v = (dots[3] - dots[0]) + (dots[2] - dots[1])
    v = v - np.dot(v, u) * u
    v = v / np.linalg.norm(v)
    return {"centre": centre, "u": u, "v": v, "normal": np.cross(u, v), "dots": dots.copy()}


def make_shooter(plan, install: int = DEFAULT_INSTALL, lens: str = C.DEFAULT_LENS,
                 shooter: InstallShooter | None = None):
    """A cached renderer of an install at (range [in], intensity, yaw [deg]).

    The helper of the pipeline tests (tests/test_vision_pipeline.py): the tool
    at its aimed pose at ``range_in``, yawed by ``yaw_deg`` about its Z axis,
    lights at ``intensity``, perfect targets, shadows off.

    Args:
        plan: The resolved assembly plan.
        install: Install number.
        lens: Lens key.
        shooter: An :class:`InstallShooter` of that install and lens to use
            (a new one if None); its targets are set perfect.

    Returns:
        ``shoot(range_in, intensity, yaw_deg=0.0) -> dict`` with ``scene``,
        ``radiance`` ({camera: (H, W, 3) float32}) and ``cams``: per camera
        with a receptacle, ``centre`` (true target centre, camera frame, m),
        ``dots_px`` (true dot image points (5, 2)) and ``expected`` (database
        expectations of every receptacle of that node, from the true camera
        pose; the own one named ``"own"``).
    """
    if shooter is None:
        shooter = InstallShooter(plan, install, lens)
    elif (shooter.install, shooter.lens) != (int(install), lens):
        raise ValueError(f"shooter renders install {shooter.install} with the {shooter.lens} lens, "
                         f"not install {install} with {lens}")
    for side in shooter.sides:
        shooter.set_fabrication(side)

    @functools.cache
    def _shoot(range_in: float, intensity: float, yaw_deg: float = 0.0):
        pose = shooter.tool_pose(range_in).copy()
        if yaw_deg:
            c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
            pose[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shooter.set_pose(pose)
        shooter.set_intensity(intensity)
        shot = {"scene": shooter.scene, "radiance": {}, "cams": {}}
        k = P.camera_matrix(lens)
        for side in ("l", "r"):
            shot["radiance"][f"cam_{side}"] = shooter.radiance(side)
        for side in shooter.sides:
            pos, rot = shooter.camera(side)
            dots_c = shooter.dots_camera(side)
            dots_px = dots_c[:, :2] / dots_c[:, 2:] * k[0, 0] + k[:2, 2]
            shot["cams"][f"cam_{side}"] = {"centre": dots_c[:4].mean(axis=0), "dots_px": dots_px,
                                           "expected": shooter.expected(side, pos, rot)}
        return shot

    _shoot.shooter = shooter
    return _shoot


def _image_rows(shooter: InstallShooter, cell: Cell, cell_index: int, image: int, seed: int,
                pipeline: P.PipelineParams | None = None) -> list[dict]:
    """Render one perturbed pose of a cell (both cameras) and run the pipeline on each image."""
    pipeline = pipeline or P.PipelineParams()
    # Every draw of an image depends on (seed, cell, image) only: any image can be
    # re-rendered alone, whatever order or process rendered the others.
    rng = np.random.default_rng([int(seed), int(cell_index), int(image)])
    d_pos, d_rot = pose_perturbation(rng)
    fab = {}
    for side in ("l", "r"):
        dots = rng.normal(0.0, cell.dot_sigma_in * C.INCH, (len(C.TARGET_DOTS_IN), 2))
        mask = rng.normal(0.0, cell.mask_sigma_in * C.INCH, 2)
        fab[side] = (dots, mask)
    ccd_rng = np.random.default_rng(rng.integers(2**63))
    sides = [s for s in ("l", "r") if s in shooter.sides]
    for side in sides:
        shooter.set_fabrication(side, *fab[side])
    shooter.set_intensity(cell.intensity)
    nominal = shooter.tool_pose(cell.range_in)
    # The system's belief: the nominal pose; the database expectations come from it.
    shooter.set_pose(nominal)
    belief = {side: shooter.camera(side) for side in sides}
    shooter.set_pose(perturbed_pose(nominal, d_pos, d_rot))
    rows = []
    for side in sides:
        row = _side_row(shooter, cell, image, side, shooter.expected(side, *belief[side]), ccd_rng, pipeline)
        _add_draws(row, *fab[side], d_pos, d_rot)
        rows.append(row)
    return rows


def _side_row(shooter: InstallShooter, cell: Cell, image: int, side: str, expected: list, ccd_rng,
              pipeline: P.PipelineParams) -> dict:
    """Render one camera at the shooter's pose, expose it and run the pipeline: the image's table row."""
    pos, rot = shooter.camera(side)
    fr = shooter.target_frame(side)
    p_c = (fr["centre"] - pos) @ rot
    u_c, v_c, n_c = fr["u"] @ rot, fr["v"] @ rot, fr["normal"] @ rot
    t0 = time.perf_counter()
    rad = shooter.radiance(side)
    t1 = time.perf_counter()
    img = ccd.expose(rad, rng=ccd_rng)
    t2 = time.perf_counter()
    res = P.estimate_pose(img, cell.lens, expected=expected, params=pipeline)
    t3 = time.perf_counter()
    ei = res.patterns[res.chosen].expected_index if res.ok and res.chosen >= 0 else -1
    own = bool(res.ok and ei >= 0 and expected[ei].name == "own")
    row = {
        "cell": cell.name, "split": cell.split, "range_in": cell.range_in, "lighting": cell.lighting,
        "light": cell.light_label, "fixed_level": cell.level if cell.lighting == "fixed" else np.nan,
        "intensity": cell.intensity, "dot_sigma_in": cell.dot_sigma_in, "mask_sigma_in": cell.mask_sigma_in,
        "lens": cell.lens, "side": side, "image": image, "shadow_scale": 0.0,
        "status": res.status, "detected": bool(own), "wrong_target": bool(res.ok and not own),
        "saturated": bool(res.saturated), "n_blobs": len(res.blobs), "n_patterns": len(res.patterns),
        "reproj_px": float(res.reproj_err_px[0]) if res.ok else np.nan,
        "angles_ambiguous": bool(res.angles_ambiguous) if res.ok else False,
        "t_render_s": t1 - t0, "t_ccd_s": t2 - t1, "t_pipeline_s": t3 - t2,
        # How the image was made (render.SUPERSAMPLE, render.FITTED_TAKE, the centroid weighting).
        "supersample": shooter.supersample, "fitted_take": shooter.fitted_take,
        "centroid_window_px": pipeline.centroid_window_px,
    }
    _add_estimate(row, res, own, p_c, u_c, v_c, n_c)
    return row


def _add_estimate(row: dict, res, own: bool, p_c, u_c, v_c, n_c) -> None:
    """The true target frame (camera frame) and the pipeline's estimate of the own target, into a row."""
    true_ang = np.asarray(N.target_angles(n_c, u_c), dtype=float)
    for j, ax in enumerate(AXES):
        row[f"true_{ax}_m"] = p_c[j]
        row[f"u_cam_{ax}"], row[f"v_cam_{ax}"], row[f"n_cam_{ax}"] = u_c[j], v_c[j], n_c[j]
        row[f"est_{ax}_m"] = float(res.position[j]) if own else np.nan
        row[f"err_{ax}_in"] = float(res.position[j] - p_c[j]) / C.INCH if own else np.nan
    for j, nm in enumerate(("roll", "pitch", "yaw")):
        row[f"true_{nm}_rad"] = true_ang[j]
        row[f"est_{nm}_rad"] = float(res.angles[0][j]) if own else np.nan


def _add_draws(row: dict, dots: np.ndarray, mask: np.ndarray, d_pos: np.ndarray, d_rot: np.ndarray) -> None:
    """An image's fabrication (per-dot offsets, mask shift [m]) and pose perturbation, into its row."""
    for j in range(len(dots)):
        row[f"dot{j}_du_m"], row[f"dot{j}_dv_m"] = dots[j]
    row["mask_du_m"], row["mask_dv_m"] = mask
    for j, nm in enumerate(("dx", "dy", "dz")):
        row[f"pose_{nm}_in"] = d_pos[j] / C.INCH
    for j, nm in enumerate(("rx", "ry", "rz")):
        row[f"pose_{nm}_deg"] = math.degrees(d_rot[j])


def _count(cell: Cell, images_per_cell: int, held_out_images: int | None) -> int:
    """Poses rendered in a cell (``held_out_images`` in a held-out cell when given)."""
    return int(held_out_images) if held_out_images and cell.split == "held_out" else int(images_per_cell)


#: Per-process shooters of the rendering workers (one GL context per lens and process).
_WORKER_SHOOTERS: dict = {}


def _cell_rows(shooters: dict, task, step=None) -> list[dict]:
    """Every image of one cell, on the shooter of its lens in ``shooters`` (made there if missing).

    ``task`` is ``(cell, cell_index, n_images, seed, plan, install, supersample,
    fitted_take, pipeline)``; the cell's global index keeps the draws of a
    one-process run. ``step()`` is called after each image (a progress bar).
    """
    cell, ci, n, seed, plan, install, supersample, fitted_take, pipeline = task
    key = (cell.lens, install, supersample, fitted_take)
    if key not in shooters:
        shooters[key] = InstallShooter(plan, install, cell.lens, supersample=supersample, fitted_take=fitted_take)
    rows = []
    for k in range(n):
        rows.extend(_image_rows(shooters[key], cell, ci, k, seed, pipeline))
        if step is not None:
            step()
    return rows


def _render_cell(task) -> list[dict]:
    """Worker of :func:`render_images`: :func:`_cell_rows` on this process's shooters."""
    return _cell_rows(_WORKER_SHOOTERS, task)


def render_images(cells: Sequence[Cell], images_per_cell: int, seed: int = 0, progress: bool = True,
                  plan=None, install: int = DEFAULT_INSTALL, held_out_images: int | None = None,
                  workers: int = 1, supersample: int | None = None, fitted_take: bool | None = None,
                  pipeline: P.PipelineParams | None = None):
    """Render, expose and run the pipeline on every image of the grid.

    Args:
        cells: The grid.
        images_per_cell: Perturbed poses per cell (each gives one image per
            camera side with a receptacle).
        seed: Seed of all draws.
        progress: Show a tqdm bar on stderr.
        plan: Assembly plan (the default plan if None).
        install: Install number.
        held_out_images: Poses per held-out cell (``images_per_cell`` if None).
        workers: Rendering processes. Every draw depends on (seed, cell,
            image) only, so the table is the same for any number of workers.
        supersample: Render block per image pixel
            (:data:`asal_batch.vision.render.SUPERSAMPLE` if None).
        fitted_take: Fitted third bracket take
            (:data:`asal_batch.vision.render.FITTED_TAKE` if None).
        pipeline: Pipeline parameters (the defaults if None).

    Returns:
        ``(images, wall_s)``: the per-image DataFrame and the loop's wall time.

    Raises:
        ValueError: For ``workers < 1``.
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    if plan is None:
        plan = load_plan()
    # Resolved here, so that spawned workers render as this process would.
    supersample = R.SUPERSAMPLE if supersample is None else int(supersample)
    fitted_take = R.FITTED_TAKE if fitted_take is None else bool(fitted_take)
    rows: list[dict] = []
    t0 = time.perf_counter()
    tasks = [(cell, ci, _count(cell, images_per_cell, held_out_images), seed, plan, install, supersample,
              fitted_take, pipeline) for ci, cell in enumerate(cells)]
    total = sum(t[2] for t in tasks)
    with tqdm(total=total, desc="render+ccd+pipeline", unit="pose", file=sys.stderr, disable=not progress) as bar:
        if int(workers) == 1:
            shooters: dict = {}
            try:
                for task in tasks:
                    rows.extend(_cell_rows(shooters, task, step=lambda: bar.update(1)))
            finally:
                for sh in shooters.values():
                    sh.close()
        else:
            # spawn: a GL context does not survive a fork.
            done: dict[int, list[dict]] = {}
            with cf.ProcessPoolExecutor(int(workers), mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(_render_cell, t): t for t in tasks}
                for fut in cf.as_completed(futures):
                    done[futures[fut][1]] = fut.result()
                    bar.update(futures[fut][2])
            for ci in sorted(done):  # the one-process order
                rows.extend(done[ci])
    return pd.DataFrame(rows), time.perf_counter() - t0
