"""Validation of the statistical camera model against the rendered-image pipeline.

The batch runs trust :mod:`asal_batch.sensing.noise` to stand for the vision
system; this study checks that trust (DESIGN.md, issue 4). Over a grid of
cells -- range (12 in down to pose E, 5.75 in; paper §7), lighting (fixed
intensities and the variable schedule, §7), target fabrication (dot-location
errors and mask shift, §3, §7), lens (12 mm, 6 mm; §3) and camera side -- it
renders many images of install 5 with MuJoCo (random small perturbations of
the camera pose, fabrication drawn per image and applied to the target's dots
in the model, so the images carry them), exposes them through the CCD model
(:mod:`asal_batch.vision.ccd`: saturation, blooming, noise) and runs the
OpenCV pose pipeline (:mod:`asal_batch.vision.pipeline`) on them. For each
cell it sets the pipeline's error per camera axis (bias, spread) and its
detection and identification rates beside the statistical model's
prediction for the same images, with the default parameters (as the batch
runs use them today) and with parameters calibrated by maximum likelihood
(:mod:`asal_batch.vision.validation.calibrate`) on a *fit* part of the grid; the
*held-out* part (alternate ranges) checks the calibration against the
issue's acceptance criteria: per-axis spread within 20 %, bias within
0.02 in, detection probability within 0.05.

Entry points: :func:`run_validation` (library), and for the command line
:func:`add_validate_arguments` / :func:`run_validate` (``asal-batch
validate``). The rendering loop is :func:`render_images`; its one-install
renderer :class:`InstallShooter` (and :func:`make_shooter`, the cached
helper the pipeline tests use) can be used alone.

The report's matched-episode section is
:func:`asal_batch.vision.sensor.matched_comparison` (the same installations
run with the rendered vision sensor and the statistical one).

Frames and units: errors are in the camera frame (OpenCV axes: x right, y
down, z forward = range) and reported in inches; the tables keep SI.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from asal_batch import constants as C
from asal_batch.vision.render import camera_pose, displace_target, scale_lights, target_geoms
from asal_batch.vision.scene import build_install_scene
from asal_batch.vision import pipeline as P

#: Install rendered: 5 (B1-T0), a two-receptacle install whose left camera
#: also sees a second target of its node (the paper's §7 multiple-target
#: case, so identification is exercised) and whose right camera sees its own.
DEFAULT_INSTALL = 5
#: Acceptance criteria of the issue (held-out cells).
SPREAD_TOLERANCE = 0.20  # |model sd / pipeline sd - 1|
BIAS_TOLERANCE_IN = 0.02  # |model bias - pipeline bias| [in]
DETECTION_TOLERANCE = 0.05  # |model P - pipeline rate|
#: Fewest pipeline poses in a cell for its spread and bias to be judged.
#: choice: 50, where a cell whose errors are normal and whose model is exact
#: fails the 20 % spread criterion by sampling alone with probability 4.7 %
#: (chi-square; 58 % from 5 poses, 22 % from 20, 0.2 % from 120).
MIN_POSES = 50
#: Replicates of the report's sampling check (:func:`exact_model_misses`).
#: choice: 200 (about 20 s on the full grid; the mean misses to about +/-0.07).
EXACT_MODEL_REPS = 200
#: Camera pose perturbation per image. choice: the tool frame is moved by
#: N(0, 0.2 in) per axis and turned by N(0, 0.5 deg) about each axis -- the
#: size of the robot's and the approach's small errors -- so a cell's images
#: are not copies of one view.
POSE_SIGMA_IN = 0.2
POSE_ROT_SIGMA_DEG = 0.5
#: Baseline fabrication of the lighting block: EpisodeConfig's default dot
#: sigma, rolled-back mask (paper §7 fix: no shift).
BASELINE_FAB = (0.01, 0.0)
#: |Standardised error| beyond which a detected image counts as an outlier in
#: :func:`outlier_onset_table`. choice: 4: a regular model image passes it on
#: one of its three axes with probability 2e-4, one drawn as a 5x outlier
#: with probability 0.8, so the table's rate reads as the outlier fraction.
OUTLIER_Z = 4.0
#: Bin edges of the brightest dot's model exposure in that table: fine
#: around 1, where a clipped dot's plateau starts to bloom.
OUTLIER_EXPOSURE_BINS = (0.0, 0.85, 0.9, 0.95, 0.975, 1.0, 1.025, 1.05, 1.1, 1.2, 1.5, math.inf)
AXES = ("x", "y", "z")
AXIS_LABELS = {"x": "camera x (lateral)", "y": "camera y (vertical)", "z": "camera z (range)"}


# ---------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of the validation grid (both camera sides are rendered in it).

    Attributes:
        range_in: Nominal tool range from the goal [in] (12 = VAP, 5.75 = pose E).
        lighting: ``"fixed"`` or ``"variable"`` (paper §7).
        level: Fixed light intensity (1.0 suits 12 in); ignored for variable.
        dot_sigma_in: Per-dot location error sigma, per axis [in].
        mask_sigma_in: Mask shift sigma, per axis [in] (laminated mask, §7).
        lens: ``"12mm"`` or ``"6mm"``.
        split: ``"fit"`` (calibration data) or ``"held_out"`` (acceptance).
    """

    range_in: float
    lighting: str
    level: float
    dot_sigma_in: float
    mask_sigma_in: float
    lens: str
    split: str = "fit"

    @property
    def intensity(self) -> float:
        """Light intensity of the cell's images (the variable schedule at its range)."""
        if self.lighting == "variable":
            from asal_batch.sensing import variable_intensity

            return float(variable_intensity(self.range_in * C.INCH))
        return float(self.level)

    @property
    def light_label(self) -> str:
        """``"variable"`` or ``"fixed 1.00"``."""
        return "variable" if self.lighting == "variable" else f"fixed {self.level:.2f}"

    @property
    def name(self) -> str:
        """Unique, readable label."""
        return (f"{self.lens} r{self.range_in:05.2f} {self.light_label.replace(' ', '')} "
                f"dot{self.dot_sigma_in:.3f} mask{self.mask_sigma_in:.3f}")


#: Grid presets: ranges, held-out ranges, fixed levels of the lighting block,
#: fabrication levels of the fabrication block (variable light), lenses,
#: images per cell, and (optionally) images per held-out cell. choice for the
#: full grid: 72 and 480 poses. The held-out cells are where the criteria are
#: judged (spread to 20 %, detection to 0.05), and they must be decided by
#: the model, not by sampling: at 120 poses a pipeline that *was* the
#: calibrated model would still fail 2.5 of the 191 held-out checks on
#: average (no failure in 5 % of draws; :func:`exact_model_misses`), the
#: over-exposed cells' errors being heavy-tailed and a detection rate near
#: 0.5 having a sampling std of 0.046. At 480 that expectation is 0.32 (no
#: failure in 74 %), so a failed check points at the model. The price is
#: render time: the 120-pose grid took 2011 s on two workers, the 360 more
#: poses per held-out cell another 57 min (other jobs sharing the two cores).
#: ``fit_fixed_levels``: more fixed levels on the fit ranges only, appended
#: after the other cells (so the draws of those keep their cell indices).
#: choice for the full grid: 0.8, 1.2 and 1.45, where the fit ranges' images
#: bleed part of the time (the closest pair's model exposure near 1.1-1.4),
#: so that the fit sees each lens's and camera's bleeding transition: with
#: the levels 0.25, 1 and 2 alone, the fit ranges hold no transition of the
#: 6 mm lens's right camera, and the held-out one at 10.5 in (fixed 1.0)
#: was missed by 0.12.
GRIDS = {
    "full": {"ranges": (12.0, 10.5, 9.0, 7.5, 5.75), "held_out": (10.5, 7.5),
             "fixed_levels": (0.25, 1.0, 2.0), "fab_levels": ((0.0, 0.0), (0.03, 0.0), (0.01, 0.03)),
             "lenses": ("12mm", "6mm"), "images": 72, "held_out_images": 480,
             "fit_fixed_levels": (0.8, 1.2, 1.45)},
    "quick": {"ranges": (12.0, 9.5, 7.0, 5.75), "held_out": (9.5,), "fixed_levels": (1.0,),
              "fab_levels": ((0.03, 0.0),), "lenses": ("12mm",), "images": 5},
    "tiny": {"ranges": (12.0, 9.0, 7.0), "held_out": (9.0,), "fixed_levels": (),
             "fab_levels": (), "lenses": ("12mm",), "images": 3},
}


def build_grid(preset: str = "full") -> list[Cell]:
    """Cells of a grid preset (:data:`GRIDS`).

    Two blocks share the variable-light, baseline-fabrication cells: the
    lighting block (fixed levels and the variable schedule, baseline
    fabrication) and the fabrication block (variable light, each fabrication
    level). Every cell is crossed with the ranges and lenses; ranges in
    ``held_out`` form the held-out part. Then, on the fit ranges only, the
    lighting block's extra levels ``fit_fixed_levels`` (after all other
    cells, so that those keep their indices and draws).

    Args:
        preset: ``"full"``, ``"quick"`` or ``"tiny"``.

    Returns:
        The list of :class:`Cell`.
    """
    g = GRIDS[preset]
    cells = []
    for lens in g["lenses"]:
        for r in g["ranges"]:
            split = "held_out" if r in g["held_out"] else "fit"
            lights = [("fixed", lv) for lv in g["fixed_levels"]] + [("variable", 1.0)]
            for mode, lv in lights:
                cells.append(Cell(r, mode, lv, *BASELINE_FAB, lens, split))
            for dot, mask in g["fab_levels"]:
                cells.append(Cell(r, "variable", 1.0, dot, mask, lens, split))
    for lens in g["lenses"]:
        for r in g["ranges"]:
            if r not in g["held_out"]:
                for lv in g.get("fit_fixed_levels", ()):
                    cells.append(Cell(r, "fixed", lv, *BASELINE_FAB, lens, "fit"))
    return cells


# ---------------------------------------------------------------------------
# Rendering one install at chosen poses, light levels and target fabrication
# ---------------------------------------------------------------------------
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
        import mujoco

        from asal_batch.vision.render import FITTED_TAKE, SUPERSAMPLE, picture_option

        self.plan = plan
        self.supersample = SUPERSAMPLE if supersample is None else int(supersample)
        self.fitted_take = FITTED_TAKE if fitted_take is None else bool(fitted_take)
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
        self._opt = picture_option()
        self._wrist_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wrist")])
        self._wrist_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wrist")
        truss = plan.truss
        strut = self.scene.install.strut
        self.sides = dict(self.scene.receptacle_sides)  # "l"/"r" -> node id
        self._dots: dict[str, list[int]] = {}
        self._mask: dict[str, int] = {}
        self._geom_pos0 = m.geom_pos.copy()
        for side, node in self.sides.items():
            self._dots[side], self._mask[side] = target_geoms(m, truss.node_names[node], strut)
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
        import mujoco

        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(pose[:3, :3], dtype=float).reshape(-1))
        self.data.mocap_pos[self._wrist_mocap] = pose[:3, 3]
        self.data.mocap_quat[self._wrist_mocap] = q
        mujoco.mj_forward(self.model, self.data)

    def set_intensity(self, intensity: float) -> None:
        """Relative housing light intensity (1.0 = the fixed level suiting 12 in, paper §7)."""
        if not (np.isfinite(intensity) and intensity >= 0):
            raise ValueError(f"intensity must be >= 0, got {intensity!r}")
        scale_lights(self.model, self._light0, intensity)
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
        import mujoco

        fr = self._frames[side]
        displace_target(self.model, self.data, self._dots[side], self._mask[side], self._geom_pos0, fr["u"],
                        fr["v"], dot_offsets, mask_shift)
        mujoco.mj_forward(self.model, self.data)

    def camera(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Camera optical centre and OpenCV axes (columns) in the install frame."""
        return camera_pose(self.model, self.data, f"cam_{side}")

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
        from asal_batch.vision.render import housing_lights, offscreen_renderer

        if self._renderer is None:
            self._renderer = offscreen_renderer(self.model, supersample=self.supersample)
        with housing_lights(self.model, cam):
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._opt)
            return self._renderer.render().copy()

    def radiance(self, side: str, headroom: float = 16.0, fitted: bool | None = None) -> np.ndarray:
        """Linear radiance (H, W, 3) of a camera, values above 8-bit white kept.

        As :func:`asal_batch.vision.render.render_radiance` (:func:`asal_batch.vision.render.bracketed_radiance`:
        dimmed takes only when some pixel clipped), with a persistent renderer.
        """
        from asal_batch.vision.render import bracketed_radiance

        return bracketed_radiance(lambda: self._render(f"cam_{side}"), self.model, headroom, self.supersample,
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


# ---------------------------------------------------------------------------
# The rendering loop
# ---------------------------------------------------------------------------
def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix of small angles about x, y, z [rad] (applied z y x)."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def _pose_perturbation(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An image's camera pose perturbation: the first draws of its generator (position [m], angles [rad])."""
    return rng.normal(0.0, POSE_SIGMA_IN * C.INCH, 3), np.radians(rng.normal(0.0, POSE_ROT_SIGMA_DEG, 3))


def _perturbed(nominal: np.ndarray, d_pos: np.ndarray, d_rot: np.ndarray) -> np.ndarray:
    """The nominal tool pose moved and turned by a perturbation, in its own frame."""
    pose = nominal.copy()
    pose[:3, :3] = nominal[:3, :3] @ _rotation(*d_rot)
    pose[:3, 3] = nominal[:3, 3] + nominal[:3, :3] @ d_pos
    return pose


def _image_rows(shooter: InstallShooter, cell: Cell, cell_index: int, image: int, seed: int,
                pipeline: P.PipelineParams | None = None) -> list[dict]:
    """Render one perturbed pose of a cell (both cameras) and run the pipeline on each image."""
    from asal_batch.vision import ccd
    from asal_batch.sensing import target_angles

    pipeline = pipeline or P.PipelineParams()
    # Every draw of an image depends on (seed, cell, image) only: any image can be
    # re-rendered alone, whatever order or process rendered the others.
    rng = np.random.default_rng([int(seed), int(cell_index), int(image)])
    d_pos, d_rot = _pose_perturbation(rng)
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
    shooter.set_pose(_perturbed(nominal, d_pos, d_rot))
    rows = []
    for side in sides:
        expected = shooter.expected(side, *belief[side])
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
        true_ang = np.asarray(target_angles(n_c, u_c), dtype=float)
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
        for j, ax in enumerate(AXES):
            row[f"true_{ax}_m"] = p_c[j]
            row[f"u_cam_{ax}"], row[f"v_cam_{ax}"], row[f"n_cam_{ax}"] = u_c[j], v_c[j], n_c[j]
            row[f"est_{ax}_m"] = float(res.position[j]) if own else np.nan
            row[f"err_{ax}_in"] = float(res.position[j] - p_c[j]) / C.INCH if own else np.nan
        for j, nm in enumerate(("roll", "pitch", "yaw")):
            row[f"true_{nm}_rad"] = true_ang[j]
            row[f"est_{nm}_rad"] = float(res.angles[0][j]) if own else np.nan
        dots, mask = fab[side]
        for j in range(len(dots)):
            row[f"dot{j}_du_m"], row[f"dot{j}_dv_m"] = dots[j]
        row["mask_du_m"], row["mask_dv_m"] = mask
        for j, nm in enumerate(("dx", "dy", "dz")):
            row[f"pose_{nm}_in"] = d_pos[j] / C.INCH
        for j, nm in enumerate(("rx", "ry", "rz")):
            row[f"pose_{nm}_deg"] = math.degrees(d_rot[j])
        rows.append(row)
    return rows


def _count(cell: Cell, images_per_cell: int, held_out_images: int | None) -> int:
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
    import pandas as pd
    from tqdm import tqdm

    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    if plan is None:
        from asal_batch.truss.script import load_plan

        plan = load_plan()
    from asal_batch.vision import render as R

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
            import concurrent.futures as cf
            import multiprocessing as mp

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


# ---------------------------------------------------------------------------
# Model predictions and cell summaries
# ---------------------------------------------------------------------------
def add_predictions(images, params_by_label: dict):
    """Add the statistical model's per-image prediction columns.

    For each ``label -> (params, use_shape)``: ``model_<label>_p_det`` (the
    detection probability), ``model_<label>_mean_<ax>_in`` and
    ``model_<label>_sd_<ax>_in`` (the error's mean and std per camera axis).

    Args:
        images: The per-image table (modified copy returned).
        params_by_label: ``{label: (NoiseModelParams, use_shape)}``.

    Returns:
        The table with the columns added.
    """
    from asal_batch.vision.validation import calibrate as K

    out = images.copy()
    batch = K.batch_from_table(out)
    for label, (params, use_shape) in params_by_label.items():
        mo = K.image_moments(params, batch, use_shape)
        out[f"model_{label}_p_det"] = np.asarray(mo.p_detect, float)
        # Over both IPPE branches (dot-level model), and with the outlier mixture.
        mean = np.asarray(mo.mixture_mean(), float) / C.INCH
        sd = np.asarray(mo.predictive_sigma(params.outlier_scale), float) / C.INCH
        for j, ax in enumerate(AXES):
            out[f"model_{label}_mean_{ax}_in"] = mean[:, j]
            out[f"model_{label}_sd_{ax}_in"] = sd[:, j]
    return out


def model_cell_spread(sd: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """A model's error spread over a cell's poses: sqrt(mean predicted variance + variance of the predicted means).

    Args:
        sd: Predicted std per pose (n, ...) (``Moments.predictive_sigma``).
        mean: Predicted mean error per pose (n, ...).

    Returns:
        The spread, shape ``sd.shape[1:]`` (the variance of one pose's mean is 0).
    """
    sd, mean = np.asarray(sd, float), np.asarray(mean, float)
    return np.sqrt(np.mean(sd**2, axis=0) + (mean.var(axis=0) if len(mean) > 1 else 0.0))


def _det_pass(diff: float) -> bool:
    return bool(abs(diff) <= DETECTION_TOLERANCE)


def _spread_pass(ratio: float) -> bool:
    return bool(abs(ratio - 1.0) <= SPREAD_TOLERANCE)


def _bias_pass(diff_in: float) -> bool:
    return bool(abs(diff_in) <= BIAS_TOLERANCE_IN)


def _spread_ci(sd: float, n: int, level: float = 0.9, kurtosis: float | None = None) -> tuple[float, float]:
    """Confidence interval of a std from a sample std of n values.

    The normal (chi-square) interval, widened for heavy tails: with a sample
    excess kurtosis ``k`` > 0 the large-sample variance of ``log s`` is
    ``(2 / (n - 1) + k / n) / 4``, and the interval is the wider of the two.
    (The over-exposed cells' errors have ``k`` of 5-25, where the normal
    interval is about half as wide as a bootstrap one.)

    Args:
        sd: Sample std.
        n: Sample size.
        level: Confidence level.
        kurtosis: Sample excess kurtosis; None or <= 0: the normal interval.

    Returns:
        ``(lo, hi)``; NaN for ``n < 2``.
    """
    from scipy import stats

    if n < 2 or not np.isfinite(sd):
        return (np.nan, np.nan)
    a = (1.0 - level) / 2.0
    lo = sd * math.sqrt((n - 1) / stats.chi2.ppf(1.0 - a, n - 1))
    hi = sd * math.sqrt((n - 1) / stats.chi2.ppf(a, n - 1))
    if kurtosis is not None and np.isfinite(kurtosis) and kurtosis > 0.0:
        half = stats.norm.ppf(1.0 - a) * 0.5 * math.sqrt(2.0 / (n - 1) + float(kurtosis) / n)
        lo, hi = min(lo, sd * math.exp(-half)), max(hi, sd * math.exp(half))
    return lo, hi


def summarise_cells(images, labels: Sequence[str]):
    """Per cell and camera side: the pipeline beside each model's prediction.

    Pipeline: detection (own target) rate, wrong-target and bled rates, status
    counts, bias and spread (std, ddof 1) of the error per axis over the
    detected images. Model: mean detection probability over all images; bias
    = mean predicted error mean, spread = sqrt(mean predicted variance +
    variance of the predicted means), both over the detected images (the
    images the pipeline's statistics are taken on).

    Args:
        images: Per-image table with prediction columns (:func:`add_predictions`).
        labels: Model labels to summarise.

    Returns:
        DataFrame, one row per (cell, side).
    """
    import pandas as pd

    keys = ["cell", "side"]
    factor_cols = ["split", "lens", "range_in", "lighting", "light", "intensity", "dot_sigma_in", "mask_sigma_in"]
    rows = []
    for (cell, side), g in images.groupby(keys, sort=False):
        det = g["detected"].to_numpy(bool)
        row = {"cell": cell, "side": side}
        for c in factor_cols:
            row[c] = g[c].iloc[0]
        row["mean_depth_in"] = float(g["true_z_m"].mean() / C.INCH)
        row["n_images"] = len(g)
        row["n_detected"] = int(det.sum())
        row["pipe_det_rate"] = float(det.mean())
        row["pipe_wrong_target_rate"] = float(g["wrong_target"].mean())
        row["pipe_bled_rate"] = float((g["status"] == "bled").mean())
        row["statuses"] = " ".join(f"{k}:{v}" for k, v in g["status"].value_counts().items())
        gd = g[det]
        for ax in AXES:
            e = gd[f"err_{ax}_in"].to_numpy(float)
            row[f"pipe_bias_{ax}_in"] = float(e.mean()) if len(e) else np.nan
            row[f"pipe_sd_{ax}_in"] = float(e.std(ddof=1)) if len(e) > 1 else np.nan
            row[f"pipe_kurt_{ax}"] = float(pd.Series(e).kurt()) if len(e) > 3 else np.nan
        for nm in ("roll", "pitch", "yaw"):
            a = np.angle(np.exp(1j * (gd[f"est_{nm}_rad"] - gd[f"true_{nm}_rad"]).to_numpy(float)))
            row[f"pipe_angle_sd_{nm}_deg"] = float(np.degrees(a.std(ddof=1))) if len(a) > 1 else np.nan
        for lb in labels:
            row[f"{lb}_p_det"] = float(g[f"model_{lb}_p_det"].mean())
            base = gd if len(gd) else g
            for ax in AXES:
                m = base[f"model_{lb}_mean_{ax}_in"].to_numpy(float)
                s = base[f"model_{lb}_sd_{ax}_in"].to_numpy(float)
                row[f"{lb}_bias_{ax}_in"] = float(m.mean())
                row[f"{lb}_sd_{ax}_in"] = float(model_cell_spread(s, m))
        rows.append(row)
    return pd.DataFrame(rows)


def acceptance_table(cells, label: str = "calibrated", min_poses: int = MIN_POSES):
    """The issue's acceptance criteria per cell, side and axis.

    Args:
        cells: :func:`summarise_cells` output.
        label: Model label judged.
        min_poses: Fewest pipeline poses for a cell's spread and bias to be
            judged (:data:`MIN_POSES`).

    Returns:
        DataFrame, one row per (cell, side) with, per axis, the spread ratio
        (model / pipeline), its 90 % interval from the pipeline's sample size
        and excess kurtosis (``pipe_kurt_<ax>``; :func:`_spread_ci`), the bias
        difference, pass flags (None where fewer than
        ``min_poses`` poses), and the detection difference, pass flag and
        the pipeline rate's 95 % Wilson interval (``pipe_det_lo/hi``).
    """
    import pandas as pd

    from asal_batch.study.summary import wilson_interval

    rows = []
    for _, c in cells.iterrows():
        row = {k: c[k] for k in ("cell", "side", "split", "lens", "range_in", "light", "dot_sigma_in",
                                 "mask_sigma_in", "n_images", "n_detected")}
        row["pipe_det_rate"] = c["pipe_det_rate"]
        row["model_p_det"] = c[f"{label}_p_det"]
        row["det_diff"] = c[f"{label}_p_det"] - c["pipe_det_rate"]
        row["det_pass"] = _det_pass(row["det_diff"])
        # 95 % Wilson interval of the pipeline's rate: how far sampling alone moves it.
        row["pipe_det_lo"], row["pipe_det_hi"] = wilson_interval(c["n_detected"], c["n_images"])
        judged = c["n_detected"] >= min_poses
        for ax in AXES:
            sd_p, sd_m = c[f"pipe_sd_{ax}_in"], c[f"{label}_sd_{ax}_in"]
            ratio = sd_m / sd_p if judged and sd_p > 0 else np.nan
            kurt = c.get(f"pipe_kurt_{ax}")  # None: a cell table from before the column
            lo, hi = _spread_ci(sd_p, int(c["n_detected"]), kurtosis=kurt) if judged else (np.nan, np.nan)
            row[f"pipe_sd_{ax}_in"] = sd_p
            row[f"pipe_kurt_{ax}"] = kurt if kurt is not None else np.nan
            row[f"model_sd_{ax}_in"] = sd_m
            row[f"spread_ratio_{ax}"] = ratio
            # Interval of model / true pipeline spread, from the pipeline's sample.
            row[f"spread_ratio_{ax}_lo"] = sd_m / hi if judged else np.nan
            row[f"spread_ratio_{ax}_hi"] = sd_m / lo if judged else np.nan
            row[f"spread_pass_{ax}"] = _spread_pass(ratio) if judged else None
            db = c[f"{label}_bias_{ax}_in"] - c[f"pipe_bias_{ax}_in"]
            row[f"bias_diff_{ax}_in"] = db if judged else np.nan
            row[f"bias_pass_{ax}"] = _bias_pass(db) if judged else None
        rows.append(row)
    return pd.DataFrame(rows)


def acceptance_summary(acc) -> dict[str, tuple[int, int]]:
    """``{criterion: (passed, judged)}`` over the rows of an acceptance table."""
    out = {"detection": (int(acc["det_pass"].sum()), len(acc))}
    for ax in AXES:
        for kind in ("spread", "bias"):
            col = acc[f"{kind}_pass_{ax}"].dropna()
            out[f"{kind} {ax}"] = (int(sum(bool(v) for v in col)), len(col))
    return out


def exact_model_misses(images, params, reps: int = 200, seed: int = 0,
                       min_poses: int = MIN_POSES) -> dict[str, float]:
    """How many held-out checks a pipeline that *is* the model would fail, from sampling alone.

    A parametric bootstrap: ``reps`` times, each held-out image's detection is
    drawn from the model's probability and each detected image's error from
    the model's distribution (both IPPE branches, the outlier mixture), on the
    poses the pipeline actually detected; the draws are judged against the
    model's own predictions by the acceptance criteria (:func:`acceptance_table`).

    Args:
        images: The per-image table (the held-out rows are used).
        params: The model's parameters.
        reps: Bootstrap replicates.
        seed: Seed of the draws.
        min_poses: As :func:`acceptance_table`.

    Returns:
        ``{criterion: mean number of failed checks}`` (the criteria of
        :func:`acceptance_summary`), plus ``"P(no miss)"``, the fraction of
        replicates in which no check of any criterion failed, and ``"reps"``.
    """
    from asal_batch.vision.validation import calibrate as K

    is_held = images["split"].to_numpy() == "held_out"
    held = images[is_held].reset_index(drop=True)
    # The whole table, as add_predictions batches it (its compiled shape is
    # reused), then the held-out rows.
    mo = K.image_moments(params, K.batch_from_table(images))

    def rows(x):
        return np.asarray(x, float)[is_held]

    p_det, mean, alt, sigma = rows(mo.p_detect), rows(mo.mean), rows(mo.mean_alt), rows(mo.sigma)
    p_alt, p_out, scale = rows(mo.p_alt), rows(mo.p_outlier), float(params.outlier_scale)
    pred_sd, mix_mean = rows(mo.predictive_sigma(params.outlier_scale)), rows(mo.mixture_mean())
    det = held["detected"].to_numpy(bool)
    # Per cell: its images, the detected ones judged, and the model's spread over them
    # (fixed: the draws do not change which poses the pipeline detected).
    cells = []
    for idx in held.groupby(["cell", "side"], sort=False).indices.values():
        dk = idx[det[idx]]
        cells.append((idx, dk, model_cell_spread(pred_sd[dk], mix_mean[dk]) if len(dk) >= min_poses else None))
    rng = np.random.default_rng(seed)
    fails = {k: 0.0 for k in ("detection", *(f"{c} {ax}" for ax in AXES for c in ("spread", "bias")))}
    clean = 0
    for _ in range(int(reps)):
        d_sim = rng.random(len(held)) < p_det
        branch = rng.random(len(held)) < p_alt
        out = rng.random(len(held)) < p_out
        err = (np.where(branch[:, None], alt, mean)
               + sigma * np.where(out, scale, 1.0)[:, None] * rng.standard_normal(mean.shape))
        miss = 0
        for idx, dk, model_sd in cells:
            if not _det_pass(d_sim[idx].mean() - p_det[idx].mean()):
                fails["detection"] += 1
                miss += 1
            if model_sd is None:
                continue
            sample = err[dk]
            ratio = model_sd / sample.std(axis=0, ddof=1)
            bias_in = (mix_mean[dk].mean(axis=0) - sample.mean(axis=0)) / C.INCH
            for j, ax in enumerate(AXES):
                if not _spread_pass(ratio[j]):
                    fails[f"spread {ax}"] += 1
                    miss += 1
                if not _bias_pass(bias_in[j]):
                    fails[f"bias {ax}"] += 1
                    miss += 1
        clean += miss == 0
    out = {k: v / reps for k, v in fails.items()}
    out["P(no miss)"] = clean / reps
    out["reps"] = float(reps)
    return out


def outlier_onset_table(images, params, z_limit: float = OUTLIER_Z,
                        bins: Sequence[float] = OUTLIER_EXPOSURE_BINS):
    """How often the pipeline's errors are outliers, against the model, by exposure and camera side.

    The blooming outliers of the model (``dot_saturated_outlier_prob``, from
    ``dot_outlier_exposure`` on) are fitted to few fit images near their
    onset; this table shows, over all detected images, where the renders'
    outliers actually start. An image is an outlier when its error, less
    the model's mean over both IPPE branches and divided by the model's std
    without outliers (``Moments.mixture_sigma``), passes ``z_limit`` on any
    axis. The model's rate is the probability of the same event under its
    own mixture, the three axes taken as independent.

    Args:
        images: Rendered-image rows (``calibrate.REQUIRED_COLUMNS`` and
            ``side``), any split.
        params: The model to compare (the calibrated one).
        z_limit: The outlier threshold on the standardised error.
        bins: Bin edges of the brightest dot's model exposure
            (``noise.exposure_terms(...).peak``, linear).

    Returns:
        DataFrame, one row per side and non-empty bin: ``side``,
        ``exposure_lo``/``exposure_hi``, ``n`` (detected images),
        ``pipe_rate`` with its 95 % Wilson interval ``pipe_lo``/``pipe_hi``,
        ``model_rate``, and ``model_p_outlier`` (the mean mixture weight).

    Raises:
        ValueError: For a non-positive ``z_limit`` or fewer than two bin edges.
    """
    import jax
    import pandas as pd
    from scipy import stats

    from asal_batch.vision.validation import calibrate as K
    from asal_batch import sensing as N
    from asal_batch.study.summary import wilson_interval

    if not (math.isfinite(z_limit) and z_limit > 0.0):
        raise ValueError(f"z_limit must be a positive number, got {z_limit!r}")
    edges = np.asarray(bins, float)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be at least two increasing edges, got {bins!r}")
    columns = ["side", "exposure_lo", "exposure_hi", "n", "pipe_rate", "pipe_lo", "pipe_hi", "model_rate",
               "model_p_outlier"]
    det_mask = images["detected"].to_numpy().astype(bool)
    if not det_mask.any():
        return pd.DataFrame(columns=columns)
    # The whole table, as add_predictions batches it: the jitted pose solves
    # and moments are then reused at that shape instead of compiled again for
    # the detected subset; the undetected rows are dropped after.
    batch = K.batch_from_table(images)
    mo = K.image_moments(params, batch)
    peak = jax.vmap(lambda p, u, v, i: N.exposure_terms(params, p, u, v, i).peak)(
        batch.p, batch.u, batch.v, batch.intensity)
    peak = np.exp(np.asarray(peak, float))[det_mask]
    err = np.asarray(batch.err, float)[det_mask]
    sd = np.asarray(mo.mixture_sigma(), float)[det_mask]
    z = (err - np.asarray(mo.mixture_mean(), float)[det_mask]) / sd
    out = np.max(np.abs(z), axis=1) > z_limit
    # The model's chance of the same event: per axis a normal of std s (in
    # units of the regular std) passes z_limit with probability 2 Phi(-z/s).
    sigma = np.asarray(mo.sigma, float)[det_mask]
    branch = np.maximum(sd**2 - sigma**2, 0.0)
    s_out = np.sqrt(params.outlier_scale**2 * sigma**2 + branch) / sd
    p_reg = 1.0 - (1.0 - 2.0 * stats.norm.sf(z_limit)) ** 3
    p_big = 1.0 - np.prod(1.0 - 2.0 * stats.norm.sf(z_limit / s_out), axis=1)
    pi = np.asarray(mo.p_outlier, float)[det_mask]
    model_rate = (1.0 - pi) * p_reg + pi * p_big
    sides = images["side"].to_numpy()[det_mask] if "side" in images.columns else np.full(len(pi), "-")
    k = np.digitize(peak, edges[1:-1])
    rows = []
    for side in sorted(set(sides)):
        for b in range(len(edges) - 1):
            m = (sides == side) & (k == b)
            n = int(m.sum())
            if n == 0:
                continue
            hits = int(out[m].sum())
            lo, hi = wilson_interval(hits, n)
            rows.append({"side": side, "exposure_lo": edges[b], "exposure_hi": edges[b + 1], "n": n,
                         "pipe_rate": hits / n, "pipe_lo": lo, "pipe_hi": hi,
                         "model_rate": float(model_rate[m].mean()), "model_p_outlier": float(pi[m].mean())})
    return pd.DataFrame(rows, columns=columns)


#: Farthest a blob's centroid may lie from a dot's projection to be that dot
#: in :func:`bloom_centroid_shifts` [px]: a dot image is 9 px (6 mm lens,
#: 12 in) to 37 px (12 mm, 5.75 in) across (9-10 px radius measured at
#: 10.5 in on the 12 mm lens, scaled by focal length / range).
_DOT_MATCH_PX = 3.0


def bloom_centroid_shifts(exposures: Sequence[float], lens: str = C.DEFAULT_LENS, range_in: float = 10.5,
                          poses: int = 20, seed: int = 1, plan=None, install: int = DEFAULT_INSTALL,
                          shooter: InstallShooter | None = None):
    """How far the CCD's bloom moves each dot's centroid, per camera side, at a set brightest-dot exposure.

    The poses are those of the full grid's variable-light, perfect-target
    cell at ``(lens, range_in)`` (with ``seed`` 1, the shipped table's). For
    each pose, side and exposure ``E`` the housing intensity is set so that
    the model's brightest dot has exposure ``E`` (a dot's radiance is the
    housing's times the intensity plus the room light's,
    :func:`~asal_batch.sensing.noise.dot_log_exposures`), the camera is
    rendered, and the image is exposed twice with the same CCD noise: with
    the CCD model's bloom and without it (``bloom_px_per_fullwell`` 0). The
    pipeline's blobs of both are matched to the dots' projections; a dot's
    shift is its centroid with bloom less without. Where the blooming
    outliers start (:func:`outlier_onset_table`), these shifts say which
    dots moved and how.

    Args:
        exposures: Brightest-dot exposures to set (model units, 1 = a dot
            facing the camera on its axis at the VAP range at intensity 1).
        lens: Lens key.
        range_in: Range of the cell [in] (one of the grid's).
        poses: Poses (the cell's first images).
        seed: Seed of the grid's draws.
        plan: Assembly plan (the default plan if None).
        install: Install number.
        shooter: A renderer of that install and lens to reuse (made if None).

    Returns:
        DataFrame, one row per matched dot: ``side``, ``exposure``, ``pose``,
        ``dot``, ``dot_exposure`` (the model's exposure of that dot),
        ``intensity``, ``x_px``, ``y_px`` (the dot centre's projection),
        ``dx_px``, ``dy_px`` (its move along image x and y, y along the CCD
        columns). :func:`bloom_scale_changes` reads the pattern's scale
        change from them.

    Raises:
        ValueError: For no such cell, a non-positive exposure or ``poses`` < 1.
    """
    import dataclasses as dc

    import jax.numpy as jnp
    import pandas as pd

    from asal_batch.vision import ccd
    from asal_batch import sensing as N
    from asal_batch.sensing.camera import intrinsics, project

    exposures = [float(e) for e in exposures]
    if not exposures or not all(math.isfinite(e) and e > 0.0 for e in exposures):
        raise ValueError(f"exposures must be positive numbers, got {exposures!r}")
    if int(poses) < 1:
        raise ValueError(f"poses must be >= 1, got {poses!r}")
    grid = build_grid("full")
    found = [(i, c) for i, c in enumerate(grid) if c.lens == lens and c.range_in == float(range_in)
             and c.lighting == "variable" and c.dot_sigma_in == 0.0 and c.mask_sigma_in == 0.0]
    if not found:
        ranges = sorted({c.range_in for c in grid})
        raise ValueError(f"no variable-light perfect-target cell for lens {lens!r} at {range_in!r} in "
                         f"(ranges: {ranges})")
    ci, cell = found[0]
    if shooter is None:
        if plan is None:
            from asal_batch.truss.script import load_plan

            plan = load_plan()
        shooter = InstallShooter(plan, install, lens)
    intr = intrinsics(lens)
    with_bloom = ccd.CCDParams()
    without = dc.replace(with_bloom, bloom_px_per_fullwell=0.0)
    nominal = shooter.tool_pose(cell.range_in)
    rows = []
    for k in range(int(poses)):
        rng = np.random.default_rng([int(seed), int(ci), int(k)])
        shooter.set_pose(_perturbed(nominal, *_pose_perturbation(rng)))
        for side in shooter.sides:
            shooter.set_fabrication(side)
            pos, rot = shooter.camera(side)
            fr = shooter.target_frame(side)
            p_c, u_c, v_c = (jnp.asarray((fr["centre"] - pos) @ rot), jnp.asarray(fr["u"] @ rot),
                             jnp.asarray(fr["v"] @ rot))
            # Exposure is linear in the intensity: housing * I + room.
            e1 = np.exp(np.asarray(N.dot_log_exposures(p_c, u_c, v_c, 1.0)[0], float))
            e0 = np.exp(np.asarray(N.dot_log_exposures(p_c, u_c, v_c, 0.0)[0], float))
            j = int(np.argmax(e1))
            px = np.asarray(project((fr["dots"] - pos) @ rot, intr), float)
            for e in exposures:
                intensity = (e - e0[j]) / (e1[j] - e0[j])
                if intensity < 0.0:
                    continue  # the room light alone is brighter
                shooter.set_intensity(intensity)
                rad = shooter.radiance(side)
                cents = []
                for params in (with_bloom, without):
                    img = ccd.expose(rad, params, rng=np.random.default_rng([int(seed), int(ci), k, 7]))
                    blobs, _ = P.find_blobs(img)
                    cents.append(np.array([b.centroid for b in blobs], float).reshape(-1, 2))
                for d in range(len(px)):
                    near = [c[np.argmin(np.linalg.norm(c - px[d], axis=1))] if len(c) else None for c in cents]
                    if any(c is None or np.linalg.norm(c - px[d]) > _DOT_MATCH_PX for c in near):
                        continue
                    rows.append({"side": side, "exposure": e, "pose": k, "dot": d,
                                 "dot_exposure": float(intensity * (e1[d] - e0[d]) + e0[d]),
                                 "intensity": float(intensity), "x_px": float(px[d][0]), "y_px": float(px[d][1]),
                                 "dx_px": float(near[0][0] - near[1][0]),
                                 "dy_px": float(near[0][1] - near[1][1])})
    return pd.DataFrame(rows, columns=["side", "exposure", "pose", "dot", "dot_exposure", "intensity", "x_px",
                                       "y_px", "dx_px", "dy_px"])


#: Brightest-dot exposures of the bloom probe that measured the model's
#: common-move defaults (:func:`bloom_common_modes`), and the two bands they
#: are summarised over: the CCD's first bloom level, and from its second on.
BLOOM_PROBE_EXPOSURES = (0.97, 0.98, 0.99, 1.0, 1.02, 1.04, 1.07, 1.1, 1.15, 1.2)
BLOOM_FIRST_BAND = (0.975, 1.05)
BLOOM_SECOND_BAND = (1.05, math.inf)


def bloom_common_modes(shifts) -> dict[str, float]:
    """The bloom's common dot moves, summarised as the statistical model's ``dot_bloom_common_*`` terms.

    From :func:`bloom_centroid_shifts` output (several cells may be
    concatenated): per image (side, exposure, pose and, where present, lens
    and range) the common radial move (:func:`bloom_scale_changes`' scale
    times the dots' RMS image radius) and the mean move along x and y; their
    RMS over the images whose brightest-dot exposure lies in
    :data:`BLOOM_FIRST_BAND`, and the ratio of the RMS in
    :data:`BLOOM_SECOND_BAND` to it. The shipped defaults come from
    ``bloom_common_modes(pd.concat([bloom_centroid_shifts(BLOOM_PROBE_EXPOSURES,
    lens, r, poses=12).assign(lens=lens, range_in=r) for lens in ("12mm",
    "6mm") for r in (12.0, 9.0)]))``, the fit ranges.

    Args:
        shifts: :func:`bloom_centroid_shifts` rows.

    Returns:
        ``radial_px``, ``x_px``, ``y_px`` (first band),
        ``second_gain_radial``, ``second_gain_x``, ``second_gain_y`` and
        ``n_first``, ``n_second`` (images per band).

    Raises:
        ValueError: If no image falls in the first band.
    """
    sc = bloom_scale_changes(shifts)
    sc["radial_px"] = sc["scale"] * sc["radius_px"]

    def rms(band):
        b = sc[(sc["exposure"] >= band[0]) & (sc["exposure"] < band[1])]
        return len(b), {ax: float(np.sqrt(np.mean(np.square(b[col])))) if len(b) else math.nan
                        for ax, col in (("radial", "radial_px"), ("x", "dx_px"), ("y", "dy_px"))}

    n1, first = rms(BLOOM_FIRST_BAND)
    if n1 == 0:
        raise ValueError(f"no probe image at a brightest-dot exposure in {BLOOM_FIRST_BAND}")
    n2, second = rms(BLOOM_SECOND_BAND)
    out = {f"{ax}_px": first[ax] for ax in ("radial", "x", "y")}
    out.update({f"second_gain_{ax}": second[ax] / first[ax] for ax in ("radial", "x", "y")})
    out.update(n_first=float(n1), n_second=float(n2))
    return out


def bloom_scale_changes(shifts):
    """The common part of the bloom's dot moves: the pattern's change of image scale, per image.

    A move shared by all dots away from (or towards) the pattern's centre
    changes the pattern's apparent size, which the planar pose reads as range:
    a relative scale change ``s`` is a range error of about ``-s`` times the
    range. Independent centroid noise hardly changes the scale (its part
    averages over the dots); the bloom of dots lit alike moves them together.

    Args:
        shifts: :func:`bloom_centroid_shifts` output.

    Returns:
        DataFrame, one row per image (side, exposure, pose, and lens and
        range where ``shifts`` has those columns) whose five dots were all
        matched: ``scale`` (the least-squares common scale change of the
        dots' moves about their mean position, ``sum(d . r) / sum(r . r)``,
        ``r`` a dot's position less the dots' mean), ``radius_px`` (the RMS
        of ``r``), ``dx_px`` and ``dy_px`` (the mean move) and ``rms_px``
        (the RMS move).

    Raises:
        ValueError: If ``shifts`` lacks the dots' positions (``x_px``, ``y_px``).
    """
    import pandas as pd

    need = {"side", "exposure", "pose", "x_px", "y_px", "dx_px", "dy_px"}
    missing = sorted(need - set(shifts.columns))
    if missing:
        raise ValueError(f"shifts lacks columns {missing} (from bloom_centroid_shifts)")
    n_dots = len(C.TARGET_DOTS_IN)
    keys = [k for k in ("lens", "range_in") if k in shifts.columns] + ["side", "exposure", "pose"]
    rows = []
    for key, g in shifts.groupby(keys, sort=True):
        if len(g) != n_dots:
            continue  # a dot unmatched: its move is unknown
        pos = g[["x_px", "y_px"]].to_numpy(float)
        mv = g[["dx_px", "dy_px"]].to_numpy(float)
        r = pos - pos.mean(axis=0)
        rows.append(dict(zip(keys, key)) | {
            "scale": float(np.sum(mv * r) / np.sum(r * r)),
            "radius_px": float(np.sqrt(np.mean(np.sum(r * r, axis=1)))),
            "dx_px": float(mv[:, 0].mean()), "dy_px": float(mv[:, 1].mean()),
            "rms_px": float(np.sqrt(np.mean(np.sum(mv * mv, axis=1))))})
    return pd.DataFrame(rows, columns=keys + ["scale", "radius_px", "dx_px", "dy_px", "rms_px"])


def _outliers_md(table) -> str:
    """The onset table as Markdown, with how to read it."""
    head = ["# Outliers versus exposure", "",
            (f"Detected images whose error passes {OUTLIER_Z:g} model standard deviations (without outliers) on "
             "any axis, per camera side and bin of the brightest dot's model exposure: the pipeline's rate with "
             "its 95 % Wilson interval, and the model's rate of the same event. Where the pipeline's interval "
             "excludes the model's rate, the model's blooming-outlier onset (`dot_outlier_exposure`) or its "
             "size (`dot_saturated_outlier_prob`) does not hold there."), ""]
    if table.empty:
        return "\n".join(head + ["No detected images.", ""])
    t = table.assign(exposure=[f"{a:g}-{b:g}" for a, b in zip(table["exposure_lo"], table["exposure_hi"])],
                     pipeline=[f"{r:.3f} [{lo:.3f}, {hi:.3f}]" for r, lo, hi in
                               zip(table["pipe_rate"], table["pipe_lo"], table["pipe_hi"])])
    md = _markdown(t, ["side", "exposure", "n", "pipeline", "model_rate", "model_p_outlier"],
                   ["side", "brightest dot exposure", "detected", "pipeline outlier rate [95 %]", "model rate",
                    "model outlier weight"], digits=3)
    return "\n".join(head + [md, ""])


# ---------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------
def _figures(images, cells, out: Path, onset=None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    files = []
    det = images[images["detected"]]
    rng = np.random.default_rng(0)
    # 1. per-axis error histograms and QQ plots (pipeline vs model).
    fig, axs = plt.subplots(2, 3, figsize=(13, 7.5))
    for j, ax in enumerate(AXES):
        e = det[f"err_{ax}_in"].to_numpy(float)
        a = axs[0, j]
        if len(e):
            samples = {}
            for lb in ("default", "calibrated"):
                m = det[f"model_{lb}_mean_{ax}_in"].to_numpy(float)
                s = det[f"model_{lb}_sd_{ax}_in"].to_numpy(float)
                samples[lb] = m + s * rng.standard_normal(len(m))
            lim = np.nanpercentile(np.abs(np.concatenate([e, samples["calibrated"]])), 99) * 1.2 or 1e-3
            bins = np.linspace(-lim, lim, 41)
            a.hist(e, bins=bins, histtype="stepfilled", alpha=0.4, label="pipeline (rendered)", density=True)
            a.hist(samples["calibrated"], bins=bins, histtype="step", lw=1.8, label="model, calibrated", density=True)
            a.hist(np.clip(samples["default"], -lim, lim), bins=bins, histtype="step", lw=1.2, ls="--",
                   label="model, default (clipped)", density=True)
            z = (e - det[f"model_calibrated_mean_{ax}_in"].to_numpy(float)) / det[
                f"model_calibrated_sd_{ax}_in"].to_numpy(float)
            q = np.sort(z)
            th = stats.norm.ppf((np.arange(1, len(q) + 1) - 0.5) / len(q))
            axs[1, j].plot(th, q, ".", ms=3)
            axs[1, j].plot([-4, 4], [-4, 4], "k-", lw=0.8)
            axs[1, j].set_ylim(-8, 8)
        a.set_title(f"error, {AXIS_LABELS[ax]} [in]")
        a.legend(fontsize=7)
        axs[1, j].set_title(f"QQ: (error - model mean) / model sd, {ax}")
        axs[1, j].set_xlabel("normal quantile")
        axs[1, j].set_ylabel("standardised pipeline error (calibrated model)")
    fig.suptitle("Pipeline errors on rendered images vs the statistical model (all detected images)")
    fig.tight_layout()
    fig.savefig(out / "errors_hist_qq.png", dpi=110)
    plt.close(fig)
    files.append("errors_hist_qq.png")

    # 2. detection rate vs range per lighting mode (baseline fabrication).
    base = cells[(cells["dot_sigma_in"] == BASELINE_FAB[0]) & (cells["mask_sigma_in"] == BASELINE_FAB[1])]
    panels = sorted({(r.lens, r.side) for r in base.itertuples()})
    fig, axs = plt.subplots(1, max(len(panels), 1), figsize=(4.5 * max(len(panels), 1), 4), squeeze=False)
    for a, (lens, side) in zip(axs[0], panels):
        sub = base[(base["lens"] == lens) & (base["side"] == side)]
        for i, (light, g) in enumerate(sub.groupby("light")):
            g = g.sort_values("range_in")
            col = f"C{i}"
            a.plot(g["range_in"], g["pipe_det_rate"], "o", color=col, label=f"{light}: pipeline")
            a.plot(g["range_in"], g["calibrated_p_det"], "-", color=col, label=f"{light}: model (cal.)")
            a.plot(g["range_in"], g["default_p_det"], ":", color=col)
        a.set_title(f"{lens}, {'left' if side == 'l' else 'right'} camera")
        a.set_xlabel("range [in]")
        a.set_ylabel("detection + identification rate")
        a.set_ylim(-0.05, 1.05)
        a.invert_xaxis()
    if panels:
        axs[0][0].legend(fontsize=7)
    fig.suptitle("Detection vs range per lighting mode (dotted: default model)")
    fig.tight_layout()
    fig.savefig(out / "detection_vs_range.png", dpi=110)
    plt.close(fig)
    files.append("detection_vs_range.png")

    # 3. spread vs range per axis (variable light), one line per fabrication level.
    var = cells[(cells["lighting"] == "variable") & (cells["n_detected"] >= 2)]
    lenses = sorted(var["lens"].unique()) or ["12mm"]
    fig, axs = plt.subplots(len(lenses), 3, figsize=(13, 3.8 * len(lenses)), squeeze=False)
    for li, lens in enumerate(lenses):
        sub = var[var["lens"] == lens]
        for j, ax in enumerate(AXES):
            a = axs[li, j]
            for i, ((dot, mask, side), g) in enumerate(sub.groupby(["dot_sigma_in", "mask_sigma_in", "side"])):
                g = g.sort_values("range_in")
                col = f"C{i}"
                lab = f"dot {dot:.2f} mask {mask:.2f} {side}"
                a.plot(g["range_in"], g[f"pipe_sd_{ax}_in"], "o", color=col, label=lab)
                a.plot(g["range_in"], g[f"calibrated_sd_{ax}_in"], "-", color=col)
            a.set_yscale("log")
            a.set_title(f"{lens}: spread, {AXIS_LABELS[ax]}")
            a.set_xlabel("range [in]")
            a.set_ylabel("std [in] (dots: pipeline, lines: model cal.)")
            a.invert_xaxis()
        axs[li, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "spread_vs_range.png", dpi=110)
    plt.close(fig)
    files.append("spread_vs_range.png")
    if onset is not None and len(onset):
        files.append(_onset_figure(onset, out, plt))
    return files


def _onset_figure(onset, out: Path, plt) -> str:
    """Outlier rate vs the brightest dot's exposure, pipeline (with intervals) and model, per side."""
    fig, a = plt.subplots(figsize=(6.5, 4.2))
    for i, (side, g) in enumerate(onset.groupby("side")):
        # A bin is drawn at its centre; the open-ended last one at its lower edge.
        hi = np.where(np.isfinite(g["exposure_hi"]), g["exposure_hi"], g["exposure_lo"])
        x = 0.5 * (g["exposure_lo"].to_numpy(float) + hi)
        col = f"C{i}"
        name = {"l": "left", "r": "right"}.get(side, side)
        a.errorbar(x, g["pipe_rate"], yerr=[g["pipe_rate"] - g["pipe_lo"], g["pipe_hi"] - g["pipe_rate"]],
                   fmt="o", color=col, ms=4, capsize=2, label=f"{name}: pipeline")
        a.plot(x, g["model_rate"], "-", color=col, label=f"{name}: model")
    a.set_xlabel("brightest dot's exposure (model)")
    a.set_ylabel(f"fraction of detected images beyond {OUTLIER_Z:g} sd")
    a.set_ylim(-0.02, 1.0)
    a.legend(fontsize=7)
    a.set_title("Blooming outliers: where they start")
    fig.tight_layout()
    fig.savefig(out / "outlier_onset.png", dpi=110)
    plt.close(fig)
    return "outlier_onset.png"


# ---------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------
def _markdown(df, columns: Sequence[str], headers: Sequence[str] | None = None, digits: int = 4) -> str:
    """Columns of a table as Markdown (``study.report.markdown_table``): floats to ``digits``
    significant digits, pass flags as pass/FAIL, unjudged cells as ``-``."""
    from asal_batch.tables import markdown_table

    headers = list(headers or columns)
    t = df[list(columns)].reset_index(drop=True)

    def flag(v):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "-"
        return ("pass" if v else "FAIL") if isinstance(v, (bool, np.bool_)) else v

    for c in t.columns:
        if t[c].dtype == bool or (t[c].dtype == object and t[c].map(lambda v: isinstance(v, (bool, np.bool_))).any()):
            t[c] = t[c].map(flag)
    t.columns = headers
    return markdown_table(t, digits={h: f".{digits}g" for h in headers})


def _cells_md(cells) -> str:
    out = ["# Validation cells: pipeline on rendered images vs the statistical model", "",
           ("One row per cell and camera side. Errors in the camera frame [in] (x right, y down, "
           "z = range); pipeline statistics over the images where it reported the own target. "
           "`det`: detection + identification rate (pipeline) or mean probability (model); "
           "`default`: NoiseModelParams() as the batch runs use it (no fabrication shape terms); "
           "`cal`: calibrated parameters with the fabrication shape terms."), ""]
    cols = ["cell", "side", "split", "n_images", "pipe_det_rate", "default_p_det", "calibrated_p_det",
            "pipe_wrong_target_rate"]
    heads = ["cell", "side", "split", "n", "det pipe", "det default", "det cal", "wrong tgt"]
    for ax in AXES:
        cols += [f"pipe_bias_{ax}_in", f"calibrated_bias_{ax}_in", f"pipe_sd_{ax}_in", f"calibrated_sd_{ax}_in",
                 f"default_sd_{ax}_in"]
        heads += [f"bias {ax} pipe", f"bias {ax} cal", f"sd {ax} pipe", f"sd {ax} cal", f"sd {ax} default"]
    out.append(_markdown(cells, cols, heads, 3))
    out += ["", "Status counts per cell:", ""]
    out.append(_markdown(cells, ["cell", "side", "statuses"]))
    return "\n".join(out) + "\n"


def _acceptance_md(acc, title: str) -> str:
    cols = ["cell", "side", "n_detected", "pipe_det_rate", "model_p_det", "det_pass"]
    heads = ["cell", "side", "n det", "det pipe", "det model", "det"]
    for ax in AXES:
        cols += [f"pipe_sd_{ax}_in", f"model_sd_{ax}_in", f"spread_ratio_{ax}", f"spread_pass_{ax}",
                 f"bias_diff_{ax}_in", f"bias_pass_{ax}"]
        heads += [f"sd {ax} pipe", f"sd {ax} model", f"ratio {ax}", f"spread {ax}", f"dbias {ax}", f"bias {ax}"]
    return f"### {title}\n\n" + _markdown(acc, cols, heads, 3) + "\n"


def _failed(flag) -> bool:
    """A pass flag of an acceptance table that is False (not None/NaN: not judged)."""
    return flag is not None and not (isinstance(flag, float) and math.isnan(flag)) and not bool(flag)


def _misses_md(acc) -> str:
    """The failed checks of an acceptance table, each with the pipeline's sampling interval."""
    lines = []
    for _, r in acc.iterrows():
        name = f"{r['cell']} {r['side']}"
        if _failed(r["det_pass"]):
            inside = "inside" if r["pipe_det_lo"] <= r["model_p_det"] <= r["pipe_det_hi"] else "outside"
            lines.append(f"- {name}: detection, model {r['model_p_det']:.3f} against {r['pipe_det_rate']:.3f} "
                         f"({int(r['n_detected'])}/{int(r['n_images'])}; 95 % interval "
                         f"{r['pipe_det_lo']:.3f}-{r['pipe_det_hi']:.3f}, the model {inside} it)")
        for ax in AXES:
            if _failed(r[f"spread_pass_{ax}"]):
                lines.append(f"- {name}: spread {ax}, ratio {r[f'spread_ratio_{ax}']:.3f} (90 % interval from "
                             f"the pipeline's {int(r['n_detected'])} poses and their excess kurtosis "
                             f"{r.get(f'pipe_kurt_{ax}', float('nan')):.1f}: {r[f'spread_ratio_{ax}_lo']:.3f}-"
                             f"{r[f'spread_ratio_{ax}_hi']:.3f})")
            if _failed(r[f"bias_pass_{ax}"]):
                lines.append(f"- {name}: bias {ax}, {r[f'bias_diff_{ax}_in']:+.4f} in")
    return "\n".join(lines) if lines else "- none"


def _summary_md(summ: dict) -> str:
    lines = ["| criterion | passed | judged |", "|---|---|---|"]
    for k, (p, n) in summ.items():
        lines.append(f"| {k} | {p} | {n} |")
    return "\n".join(lines)


def _spread_stage_md(res) -> str:
    """The calibration's spread stage, in a paragraph (or why it did not run)."""
    if res.spread_weight <= 0.0:
        why = ("switched off (`spread_weight` 0)" if np.isfinite(res.spread_start)
               else "not run (no cells with enough poses of the own target)")
        return f"Spread stage: {why}; spread loss at the end {res.spread_end:.4f}."
    return (f"Then a spread stage (`calibrate.refine_spread`): the centroid-noise and outlier parameters "
            f"({', '.join(f'`{n}`' for n in res.spread_names)}) refined on the mean NLL plus "
            f"{res.spread_weight:g} x the spread loss, the mean over the fit cells and axes of the squared log "
            f"ratio of the model's error spread to the pipeline's (the weight is cross-validated over the fit "
            f"ranges, see `calibrate.SPREAD_WEIGHT`). Spread loss: {res.spread_start:.4f} at the start, "
            f"{res.spread_ml:.4f} after maximum likelihood, {res.spread_end:.4f} at the end; mean NLL per image "
            f"{res.nll_ml:.4f} after maximum likelihood, {res.nll_end:.4f} at the end. The renders' centroid "
            "errors are deterministic pose-by-pose rendering errors, not Gaussian sensor noise, so the "
            "likelihood alone does not reproduce the cells' spreads.")


def _exact_md(exact: dict | None) -> str:
    """The parametric bootstrap of :func:`exact_model_misses`, in a paragraph."""
    if not exact:
        return "Sampling check: not run."
    per = ", ".join(f"{k} {v:.2f}" for k, v in exact.items() if k not in ("P(no miss)", "reps"))
    return (f"Sampling check (`validate.exact_model_misses`, {exact.get('reps', 0):.0f} replicates): were the "
            f"pipeline exactly the calibrated model, these held-out cells would still fail on average: {per} "
            f"checks, and pass every check in {exact['P(no miss)']:.1%} of replicates.")


def _calibration_md(res, acc_cal, acc_def, acc_fit, images, res_ns, acc_ns, exact=None) -> str:
    from asal_batch.sensing import NoiseModelParams

    default = NoiseModelParams()
    fit_r = sorted(set(images.loc[images["split"] == "fit", "range_in"]), reverse=True)
    held_r = sorted(set(images.loc[images["split"] == "held_out", "range_in"]), reverse=True)
    out = ["# Calibration of the statistical camera model", "",
           ("Maximum likelihood (optax Adam on the mean negative log-likelihood per image; the likelihood is "
           "documented in `asal_batch/sensing/calibrate.py`) on the *fit* part of the grid, checked on the "
           "*held-out* part."), "", _spread_stage_md(res), "",
           (f"- fit ranges [in]: {', '.join(f'{r:g}' for r in fit_r)}; held-out ranges [in]: "
           f"{', '.join(f'{r:g}' for r in held_r)} (every lighting, fabrication, lens and side at each)."),
           (f"- images in the fit: {res.n_images} ({res.n_detected} with a pose of the own target); "
           f"held-out images: {int((images['split'] == 'held_out').sum())}."),
           f"- mean NLL per image: {res.nll_start:.4f} at the start, {res.nll_end:.4f} fitted.",
           "- written to `noise_params.json` (flat `{name: value}`, `NoiseModelParams.load_json`).", "",
           "## Parameters", "",
           "| parameter | default | start | fitted | fitted? | why |", "|---|---|---|---|---|---|"]
    for name in NoiseModelParams.field_names():
        d, s, f = getattr(default, name), getattr(res.start, name), getattr(res.params, name)
        why = res.reasons.get(name, "kept: not identified by these images")
        out.append(f"| {name} | {d:.5g} | {s:.5g} | {f:.5g} | {'yes' if name in res.names else 'no'} | {why} |")
    out += ["", ("Lengths in metres as in `NoiseModelParams`. With `dot_model = 1` the target-level terms "
            "(`pixel_sigma_*`, `fab_gain`, the shape gains) are unused; `fab_fit_limit_px` is the limit on "
            "the planar pose's RMS reprojection error (the pipeline's is 1.5 px)."), "",
            "## Acceptance (held-out cells)", "",
            (f"Criteria: per-axis spread within {SPREAD_TOLERANCE:.0%} (|model sd / pipeline sd - 1|), bias "
            f"within {BIAS_TOLERANCE_IN} in, detection probability within {DETECTION_TOLERANCE}. Spread and "
            f"bias are judged where the pipeline gave at least {MIN_POSES} poses. The spread ratio's 90 % "
            "interval from the pipeline's sample size is in `acceptance.csv` (`spread_ratio_*_lo/hi`): with "
            "few images per cell a 20 % criterion is at the edge of what the sample resolves."), "",
            "Calibrated parameters:", "", _summary_md(acceptance_summary(acc_cal)), "",
            "Failed checks of the calibrated parameters:", "", _misses_md(acc_cal), "",
            _exact_md(exact), "",
            "Default parameters (for comparison):", "", _summary_md(acceptance_summary(acc_def)), "",
            ("The target-level model with its fabrication shape terms, calibrated the same way "
             "(`noise_params_target.json`, for comparison; mean NLL per image "
             f"{res_ns.nll_start:.4f} -> {res_ns.nll_end:.4f}):"), "",
            _summary_md(acceptance_summary(acc_ns)), "",
            ("`noise_params.json` is the dot-level model (`dot_model = 1`): every batch episode projects its "
             "drawn per-dot offsets and mask shift through the true camera pose and solves the pipeline's "
             "planar pose (`noise.planar_pose`, IPPE in JAX), so fabrication reaches the estimate through the "
             "estimator itself. Each dot is lit by the housing lamps and the room light (`exposure_model = "
             "1`): the dimmest dot decides whether the target is lit, the closest pair whether it bleeds. "
             "Fitted: the centroid noise (with its saturated part, stronger along the CCD columns), the "
             "apparent plane of the dots, the outlier rates (with their onset at the blooming exposure), the "
             "lighting thresholds and the fit-rejection limit."),
            "",
            "Calibrated parameters on the fit cells (in-sample):", "", _summary_md(acceptance_summary(acc_fit)), "",
            _acceptance_md(acc_cal, "Held-out cells, calibrated parameters"), "",
            _acceptance_md(acc_def, "Held-out cells, default parameters"), "",
            _acceptance_md(acc_ns, "Held-out cells, target-level model with shape terms"), "",
            "## Parameters of the target-level fit", "",
            "| parameter | fitted | fitted? |", "|---|---|---|"]
    for name in NoiseModelParams.field_names():
        out.append(f"| {name} | {getattr(res_ns.params, name):.5g} | {'yes' if name in res_ns.names else 'no'} |")
    return "\n".join(out) + "\n"


def _machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "")}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        info["load_average"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return info


def _performance_md(images, wall_s: float, machine: dict, load_start: str, stages: dict) -> str:
    n = len(images)
    per = {k: float(images[k].mean()) for k in ("t_render_s", "t_ccd_s", "t_pipeline_s")}
    lines = ["# Performance: render + CCD + pipeline", "",
             (f"- images: {n} ({n // max(images['side'].nunique(), 1)} poses x cameras), "
             f"{C.IMAGE_WIDTH_PX} x {C.IMAGE_HEIGHT_PX} px, shadows off"),
             (f"- wall time of the rendering loop: {wall_s:.1f} s -> **{n / wall_s:.2f} images/s** "
             f"({wall_s / max(n, 1) * 1000:.0f} ms per image, scene updates and bookkeeping included)"),
             (f"- mean per image: render (HDR radiance, dimmed takes only when clipped) "
             f"{per['t_render_s'] * 1000:.0f} ms, CCD model {per['t_ccd_s'] * 1000:.0f} ms, pipeline "
             f"{per['t_pipeline_s'] * 1000:.0f} ms"),
             (f"- pipeline time, 95th percentile: {images['t_pipeline_s'].quantile(0.95) * 1000:.0f} ms "
             "(many blobs: other targets of the node in view)")]
    if "supersample" in images:  # tables rendered before these settings were recorded lack them
        lines.append(f"- renders: supersample {sorted(images['supersample'].unique().tolist())}, fitted take "
                     f"{sorted(images['fitted_take'].astype(bool).unique().tolist())}, centroid window "
                     f"{sorted(images['centroid_window_px'].unique().tolist())} px")
    lines += ["", "## Stages [s]", ""]
    lines += [f"- {k}: {v:.1f}" for k, v in stages.items()]
    lines += ["", "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in machine.items()]
    lines.append(f"- load average at the start: {load_start}")
    lines += ["", ("The load average counts other jobs sharing the machine: the numbers are what this run got, "
              "not the hardware's best.")]
    return "\n".join(lines) + "\n"


def matched_comparison_section(out_dir, quick: bool, seed: int, plan=None, progress: bool = True) -> str:
    """The matched-episode comparison (:func:`asal_batch.vision.sensor.matched_comparison`).

    Args:
        out_dir: Report folder (the comparison writes its own files there).
        quick: Its smoke size.
        seed: Study seed.
        plan: Assembly plan (the default plan if None).
        progress: Show progress bars.

    Returns:
        Markdown: the comparison's section of the report.
    """
    from asal_batch.vision.sensor import matched_comparison

    text = matched_comparison(str(out_dir), quick, seed, plan=plan, progress=progress)
    return text if text.lstrip().startswith("#") else "## Matched episodes\n\n" + text


# ---------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------
def run_validation(out_dir, quick: bool = False, seed: int = 0, progress: bool = True,
                   images_per_cell: int | None = None, grid: str | None = None, steps: int = 1500,
                   plan=None, matched: bool | None = None, spread_weight: float | None = None,
                   workers: int = 1) -> dict:
    """Run the validation study and write its report.

    Args:
        out_dir: Report folder (created).
        quick: The small grid (:data:`GRIDS` ``"quick"``: 12 mm lens, four
            ranges, a minute or two on two cores) instead of the full one.
        seed: Seed of every draw.
        progress: tqdm bar on stderr over the rendering loop.
        images_per_cell: Perturbed poses per cell (the grid's default if None).
        grid: Grid preset overriding ``quick`` (``"tiny"`` for tests).
        steps: Adam steps of the calibration.
        plan: Assembly plan (the default plan if None).
        matched: Run the matched-episode hook (``asal_batch.vision.sensor``);
            None: run it except on the ``"tiny"`` grid (tests).
        spread_weight: Weight of the calibration's spread stage
            (:func:`asal_batch.vision.validation.calibrate.calibrate`); None: its default,
            0: maximum likelihood only.
        workers: Rendering processes (:func:`render_images`).

    Returns:
        Dict with ``out_dir``, ``files`` (written, relative), ``n_images``,
        ``images_per_s``, ``params`` (the calibrated NoiseModelParams),
        ``calibration`` (the CalibrationResult), ``acceptance`` (criterion ->
        (passed, judged) on the held-out cells, calibrated) and
        ``acceptance_default`` (the same for the default parameters),
        ``params_target`` / ``acceptance_target`` (the fit of the target-level
        model with its shape terms, for comparison; formerly without the
        fabrication shape terms), ``exact_model_misses``
        (:func:`exact_model_misses` of the calibrated parameters).
    """

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    preset = grid or ("quick" if quick else "full")
    cells_grid = build_grid(preset)
    n_per = int(images_per_cell or GRIDS[preset]["images"])
    if n_per < 1:
        raise ValueError(f"images_per_cell must be >= 1, got {n_per}")
    try:
        load_start = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load_start = "-"
    if plan is None:
        from asal_batch.truss.script import load_plan

        plan = load_plan()
    n_held = max(n_per, int(GRIDS[preset].get("held_out_images", 0)))
    images, wall = render_images(cells_grid, n_per, seed=seed, progress=progress, plan=plan,
                                 held_out_images=n_held, workers=workers)
    if matched is None:
        matched = preset != "tiny"
    header = (f"Grid `{preset}`: {len(cells_grid)} cells x {n_per} poses ({n_held} per held-out cell) x "
              f"camera sides = {len(images)} rendered images of install {DEFAULT_INSTALL}, seed {seed}.")
    return _analyse(images, out, wall, load_start, header, steps=steps, matched=matched,
                    quick=preset != "full", seed=seed, plan=plan, progress=progress, spread_weight=spread_weight)


def reanalyse(images_csv, out_dir, steps: int = 1500, spread_weight: float | None = None) -> dict:
    """Calibrate and report again from a saved ``images.csv``, without rendering.

    Args:
        images_csv: ``images.csv`` of an earlier :func:`run_validation`.
        out_dir: Report folder (may be the same).
        steps: Adam steps.
        spread_weight: As :func:`run_validation`.

    Returns:
        As :func:`run_validation` (``images_per_s`` from the saved per-image times).
    """
    import pandas as pd

    images = pd.read_csv(images_csv)
    images = images[[c for c in images.columns if not c.startswith("model_")]]
    for col in ("detected", "wrong_target", "saturated", "angles_ambiguous"):
        images[col] = images[col].astype(bool)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall = float(images[["t_render_s", "t_ccd_s", "t_pipeline_s"]].to_numpy().sum())
    header = (f"Re-analysis of `{images_csv}`: {len(images)} rendered images (render time: the sum of the "
              "saved per-image times).")
    return _analyse(images, out, wall, "-", header, steps=steps, matched=False, quick=True, seed=0,
                    spread_weight=spread_weight)


def _analyse(images, out: Path, wall: float, load_start: str, header: str, steps: int, matched: bool,
             quick: bool, seed: int, plan=None, progress: bool = False,
             spread_weight: float | None = None) -> dict:
    """Calibrate on the fit part, predict, summarise, check, plot and write the report."""
    from asal_batch.vision.validation import calibrate as K
    from asal_batch.sensing import NoiseModelParams

    t_stage = time.perf_counter()
    fit_rows = images[images["split"] == "fit"]
    # The dot-level model (the pipeline's own estimator on the fabricated dots)
    # is the calibrated model; the target-level model with its fabrication
    # shape terms is fitted beside it for comparison.
    fit_batch = K.batch_from_table(fit_rows)  # shared by both fits
    res = K.calibrate(fit_rows, out / "noise_params.json", steps=steps, dot_model=True, batch=fit_batch,
                      spread_weight=spread_weight)
    res_ns = K.calibrate(fit_rows, out / "noise_params_target.json", steps=steps, use_shape=True,
                         batch=fit_batch)
    t_cal = time.perf_counter() - t_stage
    t_stage = time.perf_counter()
    images = add_predictions(images, {"default": (NoiseModelParams(), False), "calibrated": (res.params, True),
                                      "target": (res_ns.params, True)})
    cells = summarise_cells(images, ["default", "calibrated", "target"])
    held = cells[cells["split"] == "held_out"]
    acc_cal = acceptance_table(held, "calibrated")
    acc_def = acceptance_table(held, "default")
    acc_ns = acceptance_table(held, "target")
    acc_fit = acceptance_table(cells[cells["split"] == "fit"], "calibrated")
    exact = exact_model_misses(images, res.params, reps=EXACT_MODEL_REPS, seed=seed)

    files = []
    images.to_csv(out / "images.csv", index=False)
    cells.to_csv(out / "cells.csv", index=False)
    acc_cal.assign(model="calibrated").to_csv(out / "acceptance.csv", index=False)
    (out / "cells.md").write_text(_cells_md(cells), encoding="utf-8")
    (out / "calibration.md").write_text(_calibration_md(res, acc_cal, acc_def, acc_fit, images, res_ns, acc_ns,
                                                        exact), encoding="utf-8")
    files += ["images.csv", "cells.csv", "acceptance.csv", "cells.md", "calibration.md", "performance.md",
              "noise_params.json",
              "noise_params_target.json"]
    onset = outlier_onset_table(images, res.params)
    onset.to_csv(out / "outliers.csv", index=False)
    (out / "outliers.md").write_text(_outliers_md(onset), encoding="utf-8")
    files += ["outliers.csv", "outliers.md"]
    files += _figures(images, cells, out, onset)
    t_report = time.perf_counter() - t_stage
    t_matched = time.perf_counter()
    if matched:
        matched_md = matched_comparison_section(out, quick, seed, plan=plan, progress=progress)
    else:
        matched_md = ("## Matched episodes (vision sensor vs statistical sensor)\n\n"
                      "Not run (switched off for this run).\n")
    t_matched = time.perf_counter() - t_matched
    summ = acceptance_summary(acc_cal)
    summ_def = acceptance_summary(acc_def)
    report = ["# Vision validation study", "",
              header, "",
              "- `cells.md` / `cells.csv`: per cell and side, pipeline vs model (default and calibrated)",
              ("- `calibration.md`, `noise_params.json` (the dot-level model), `noise_params_target.json` "
               "(the target-level model with fabrication shape terms, for comparison), "
               "`acceptance.csv`: the fits, the split, the acceptance table"),
              "- `images.csv`: one row per rendered image (the calibration's input)",
              ("- `outliers.md` / `outliers.csv`: how often the errors are outliers, pipeline vs model, by the "
               "brightest dot's exposure and camera side"),
              ("- `errors_hist_qq.png`, `detection_vs_range.png`, `spread_vs_range.png`, `outlier_onset.png`: "
               "figures"),
              "- `performance.md`: images per second", "",
              "## Acceptance on the held-out cells", "",
              "Calibrated (with `fab_shape`, `noise_params.json`):", "", _summary_md(summ), "",
              "Target-level model with shape terms, calibrated (`noise_params_target.json`):", "",
              _summary_md(acceptance_summary(acc_ns)), "",
              "Default parameters:", "", _summary_md(summ_def), "",
              "## Rendering notes", "",
              ("- Only the rendering camera's housing lights are on: MuJoCo's OpenGL renderer uses at most 8 "
              "lights (headlight included), and with both housings (10 lights) the right camera lost three of "
              "its five, rendering its target at half brightness."),
              "- Shadows off: the model's shadow term is given `shadow_scale = 0` for these images.",
              ("- Fabrication is drawn per image and per target (per-dot N(0, dot sigma) per axis, mask shift "
              "N(0, mask sigma) per axis) and moved into the model's dot geoms; the truth is the nominal "
              "(unfabricated) target centre."), "", matched_md]
    (out / "report.md").write_text("\n".join(report) + "\n", encoding="utf-8")
    files.append("report.md")
    stages = {"render + CCD + pipeline": wall, "calibration (optax, incl. JIT compile)": t_cal,
              "predictions, tables, figures": t_report,
              "matched-episode hook": t_matched if matched else float("nan")}
    (out / "performance.md").write_text(_performance_md(images, wall, _machine(), load_start, stages),
                                        encoding="utf-8")
    return {"out_dir": str(out), "files": files, "n_images": len(images), "images_per_s": len(images) / wall,
            "params": res.params, "calibration": res, "acceptance": summ, "acceptance_default": summ_def,
            "exact_model_misses": exact,
            "params_target": res_ns.params, "acceptance_target": acceptance_summary(acc_ns)}


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------
def add_validate_arguments(p) -> None:
    """Arguments of ``asal-batch validate``."""
    p.add_argument("--quick", action="store_true",
                   help="small grid (12 mm lens, 4 ranges, few images): a minute or two on two cores")
    p.add_argument("--out", metavar="DIR", default=os.path.join("results", "validation"),
                   help="report folder (default results/validation)")
    p.add_argument("--seed", type=int, default=0, help="seed of every draw (default 0)")
    p.add_argument("--images-per-cell", metavar="N", type=int, default=None,
                   help=f"perturbed poses per cell (default {GRIDS['full']['images']}, "
                        f"{GRIDS['quick']['images']} with --quick)")
    p.add_argument("--spread-weight", metavar="W", type=float, default=None,
                   help="weight of the calibration's spread stage (default: the cross-validated "
                        "asal_batch.vision.validation.calibrate.SPREAD_WEIGHT; 0: maximum likelihood only)")
    p.add_argument("--workers", metavar="N", type=int, default=1,
                   help="rendering processes (default 1; the images are the same for any N)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_validate(args) -> int:
    """Run ``asal-batch validate``; prints the acceptance summary, returns 0."""
    if args.images_per_cell is not None and args.images_per_cell < 1:
        raise ValueError(f"--images-per-cell must be >= 1, got {args.images_per_cell}")
    if args.spread_weight is not None and args.spread_weight < 0:
        raise ValueError(f"--spread-weight must be >= 0, got {args.spread_weight}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    t0 = time.perf_counter()
    res = run_validation(args.out, quick=args.quick, seed=args.seed, progress=not args.no_progress,
                         images_per_cell=args.images_per_cell, spread_weight=args.spread_weight,
                         workers=args.workers)
    print(f"validation: {res['n_images']} images ({res['images_per_s']:.2f} images/s), "
          f"{time.perf_counter() - t0:.0f} s; report in {res['out_dir']}")
    for k, (p, n) in res["acceptance"].items():
        ns, de = res["acceptance_target"][k], res["acceptance_default"][k]
        ex = res["exact_model_misses"].get(k, float("nan"))
        if n == 0:
            print(f"  held-out {k:9s}: not judged (no held-out cell has {MIN_POSES} poses of the own target)")
            continue
        print(f"  held-out {k:9s}: {p}/{n} cells pass (target-level model {ns[0]}/{ns[1]}, "
              f"default params {de[0]}/{de[1]}; an exact model would miss {ex:.2f} from sampling)")
    print("  calibrated parameters: " + json.dumps({k: round(v, 6) for k, v in res["params"].to_dict().items()}))
    return 0
