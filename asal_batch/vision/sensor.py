"""The ``vision`` sensor: installation episodes whose camera images are rendered.

The batch runs trust the statistical camera model (:mod:`asal_batch.sensing`).
This module runs the same episodes -- the same draws from (seed, point, episode),
the same controller (:mod:`asal_batch.guidance.procedure`), the same grasp plant --
with the camera model replaced by what the laboratory did: render what each
end-effector camera sees (MuJoCo, offscreen), turn it into a CCD frame
(:mod:`asal_batch.vision.ccd`) and run the OpenCV pose pipeline
(:mod:`asal_batch.vision.pipeline`) on it.

One approach tick, for each camera:

1. :func:`~asal_batch.guidance.procedure.tick_pose` (jitted) says where the robot
   really put the tool, and the light level of this image.
2. The install's scene (built once per install and lens) gets the end-effector on
   the mocap wrist at that true pose, and a world camera at the true camera pose
   (the episode's mounting error included). The episode's structural offsets of the
   target (strut-length errors, receptacle misalignment, base error, vibration) are
   applied to the camera instead, as the opposite displacement: rendering depends
   only on the camera-target relative pose, and this keeps one compiled model per
   install. The target's fabrication errors move its dot geoms in the target plane.
3. The housing lights are set to the image's intensity, the episode's failed lamps
   (paper §6) dark; the frame is rendered as
   radiance (bracketed when it saturates, :func:`asal_batch.vision.render.render_radiance`),
   exposed through the CCD model with noise seeded from (seed, point, episode,
   attempt, tick, camera), and processed by the pipeline with the database
   expectations the controller has (nominal targets, seen from the commanded pose).
4. The pipeline's answer -- pose of the chosen target, or a failure status --
   becomes the controller's input for :func:`~asal_batch.guidance.procedure.tick_decide`.

The grasp that follows is the plant of the batch runs, batched over the
episodes: :class:`VisionSensor` plugs this approach into
:meth:`asal_batch.runner.Runner.run_batch`. :mod:`asal_batch.vision.episodes`
runs whole studies of such episodes and the matched comparison of both sensors.

What the rendered path leaves out (a choice, for speed): shadows (the noise
model's ``shadow_scale`` bias has no counterpart here unless ``shadows=True``).
The fabrication errors are the episode's own: each dot of a target is moved by
its drawn placement error plus the mask shift, the draws from which the
statistical sensor takes its ``fab_bias`` and ``fab_shape``.
"""


from __future__ import annotations

import dataclasses
import functools
import xml.etree.ElementTree as ET
from typing import Callable, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.guidance import procedure as P
from asal_batch.vision import ccd
from asal_batch.vision import pipeline as PL
from asal_batch.vision.projection import project_world
from asal_batch.vision.render import (
    bracketed_radiance,
    displace_target,
    housing_lights,
    lamp_intensities,
    offscreen_renderer,
    picture_option,
    scale_lights,
    target_geoms,
)
from asal_batch.vision.scene import build_install_scene, mat_to_quat

IN = C.INCH
#: Margin a dot must keep from the image border to count as in view [px]. choice:
#: the pipeline needs the whole dot to centroid it.
IN_VIEW_MARGIN_PX = 4.0
#: MuJoCo camera axes from OpenCV axes: x right, y up, z backward.
_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])
#: Grasp batch size of the rendered sensor (its episodes are padded to a multiple).
#: choice: 16, the native-plant batch of tests/test_episodes.py, so a test session compiles it once.
VISION_GRASP_BATCH = 16


# ----------------------------------------------------------------------------- jitted pieces
@functools.lru_cache(maxsize=1)
def _fns():
    """Jitted single-episode pieces of the approach (compiled once per process)."""

    def init(table, knobs, params):
        row = jax.tree.map(lambda x: x[params.install], table)
        return P.approach_init(knobs, row), P.approach_keys(params)

    def pose(table, knobs, params, st, key):
        row = jax.tree.map(lambda x: x[params.install], table)
        tp = P.tick_pose(knobs, params, row, st, key)
        keys = jax.random.split(tp.k_img, 2)
        # The structure's jitter at this image, drawn as the noise sensor draws it.
        vib = jax.vmap(lambda k: knobs.vibration_sigma * jax.random.normal(jax.random.fold_in(k, 3), (3,)))(keys)
        cams = jax.vmap(lambda s: P.camera_true(params, tp.p_true, tp.r_true, s))(jnp.arange(2))
        own = row.target[:, 0] + params.target_offset + vib
        return tp, cams, own

    def decide(table, knobs, nparams, params, st, tp, sels, owns):
        row = jax.tree.map(lambda x: x[params.install], table)
        consts = P.approach_consts(knobs, nparams, row)
        return P.tick_decide(knobs, consts, params, row, st, tp, sels, owns)

    def noise(table, knobs, nparams, params, tp):
        row = jax.tree.map(lambda x: x[params.install], table)
        return P.noise_sense(knobs, P.approach_consts(knobs, nparams, row), params, row, tp)

    return {"init": jax.jit(init), "pose": jax.jit(pose), "decide": jax.jit(decide), "noise": jax.jit(noise),
            "finish": jax.jit(P.approach_finish)}


# ----------------------------------------------------------------------------- scenes
@dataclasses.dataclass
class VisionScene:
    """One install's compiled scene, prepared for rendering at arbitrary poses.

    Attributes:
        scene: The :class:`asal_batch.vision.scene.InstallScene`.
        model: Compiled ``mujoco.MjModel`` (with two world cameras ``vis_l``/``vis_r``).
        data: Its ``mujoco.MjData``.
        cam_ids: World camera ids, left and right.
        light_ids: Housing light ids per side.
        light_base: Diffuse, specular and ambient of the model's lights at intensity 1.
        own_dots: Dot geom ids of each end's own target (None where no receptacle).
        own_masks: Mask geom id of each end's own target (-1 where no receptacle).
        geom_pos0: The model's ``geom_pos`` as built (every episode's fabrication starts from it).
        scene_centre: Own target centre in the compiled scene (2, 3) [m].
    """

    scene: object
    model: object
    data: object
    cam_ids: tuple[int, int]
    light_ids: list
    light_base: tuple[np.ndarray, np.ndarray, np.ndarray]
    own_dots: list
    own_masks: list
    geom_pos0: np.ndarray
    scene_centre: np.ndarray
    renderer: object = None


#: Scenes kept per process (each holds a compiled model and an OpenGL context).
SCENE_CACHE_SIZE = 8
_SCENES: dict = {}


def vision_scene(plan, number: int, lens: str, gravity_scale: float, shadows: bool = False) -> VisionScene:
    """The rendering scene of an install (cached: the last :data:`SCENE_CACHE_SIZE`).

    Args:
        plan: The resolved assembly plan.
        number: Install number (1-based).
        lens: Lens key.
        gravity_scale: Deflection scale.
        shadows: Keep the housing lights' shadows (four times slower on llvmpipe).

    Returns:
        The :class:`VisionScene`.
    """
    key = (id(plan), number, lens, float(gravity_scale), bool(shadows))
    if key in _SCENES and _SCENES[key][0] is plan:
        return _SCENES[key][1]
    vs = _build_vision_scene(plan, number, lens, gravity_scale, shadows)
    while len(_SCENES) >= SCENE_CACHE_SIZE:
        old = _SCENES.pop(next(iter(_SCENES)))[1]
        if old.renderer is not None:
            old.renderer.close()
    _SCENES[key] = (plan, vs)
    return vs


def _build_vision_scene(plan, number, lens, gravity_scale, shadows) -> VisionScene:
    scene = build_install_scene(plan, number, gravity_scale=gravity_scale, lens=lens, finger_joints=False,
                                obstacle_pairs=False)
    root = ET.fromstring(scene.xml)
    world = root.find("worldbody")
    for side in "lr":
        ET.SubElement(world, "camera", {"name": f"vis_{side}", "pos": "0 0 0", "quat": "1 0 0 0",
                                        "fovy": f"{C.fovy_deg(lens):.9g}"})
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    if not shadows:
        model.light_castshadow[:] = 0
    cam_ids = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"vis_{s}") for s in "lr")
    light_ids = [[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, f"light_{s}{k}")
                  for k in range(C.LIGHTS_PER_HOUSING)] for s in "lr"]
    truss, ins = plan.truss, scene.install
    own, masks, centre = [], [], np.zeros((2, 3))
    for s, side in enumerate("lr"):
        node = scene.receptacle_sides.get(side)
        if node is None:
            own.append(None)
            masks.append(-1)
            continue
        gid, mask = target_geoms(model, truss.node_names[node], ins.strut)
        own.append(gid)
        masks.append(mask)
        centre[s] = data.geom_xpos[gid[:4]].mean(axis=0)
    return VisionScene(scene=scene, model=model, data=data, cam_ids=cam_ids, light_ids=light_ids,
                       light_base=(model.light_diffuse.copy(), model.light_specular.copy(),
                                   model.light_ambient.copy()),
                       own_dots=own, own_masks=masks, geom_pos0=model.geom_pos.copy(), scene_centre=centre)


def _set_fabrication(vs: VisionScene, row, dot_offsets: np.ndarray, mask_shift: np.ndarray) -> None:
    """Put each own target's dots and mask where the episode's fabrication put them
    (:func:`asal_batch.vision.render.displace_target`)."""
    for s in range(2):
        if vs.own_dots[s] is None:
            continue
        displace_target(vs.model, vs.data, vs.own_dots[s], vs.own_masks[s], vs.geom_pos0, row.target[s][1],
                        row.target[s][2], dot_offsets[s], mask_shift[s])


def _render(vs: VisionScene, width: int, height: int, headroom: float = 16.0) -> list[np.ndarray]:
    """Radiance of both world cameras (bracketed only where the 8-bit frame clips)."""
    if vs.renderer is None:
        vs.renderer = offscreen_renderer(vs.model, width, height)
    r = vs.renderer
    opt = picture_option()
    m = vs.model

    def shoot(cam, side):
        with housing_lights(m, f"vis_{side}"):
            r.update_scene(vs.data, camera=cam, scene_option=opt)
            return r.render().copy()

    ss = vs.renderer.height // height
    return [bracketed_radiance(lambda c=cam, s=side: shoot(c, s), m, headroom, ss) for side, cam in zip("lr", vs.cam_ids)]


def _dots(view) -> np.ndarray:
    """Nominal dot positions (5, 3) of a target given as (centre, u, v, normal)."""
    c, u, v = (np.asarray(x, float) for x in view[:3])
    return c + N.DOT_UV[:, :1] * u + N.DOT_UV[:, 1:] * v


class ImageRecord:
    """What one camera saw at one tick (for replay): image, pipeline result, truth."""

    def __init__(self, tick, side, image, result, truth_cam, range_in, intensity):
        self.tick, self.side, self.image, self.result = tick, side, image, result
        self.truth_cam, self.range_in, self.intensity = truth_cam, range_in, intensity
        self.attempt = 0


def _place_cameras(vs: VisionScene, tp, cams, own_true: np.ndarray, lamps=None) -> None:
    """Pose the scene for one image pair: the end-effector (and its lights) at the
    true tool pose, the lights at the image's intensity (a failed lamp dark, paper
    §6), and each world camera at its true pose less the target's structural offset
    (the opposite displacement)."""
    m, d = vs.model, vs.data
    d.mocap_pos[0] = np.asarray(tp.p_true)
    d.mocap_quat[0] = mat_to_quat(np.asarray(tp.r_true))
    scale_lights(m, vs.light_base, lamp_intensities(float(tp.intensity), lamps),
                 [lid for ids in vs.light_ids for lid in ids])
    cam_pos, cam_rot = (np.asarray(x, float) for x in cams)
    for s in range(2):
        delta = own_true[s] - vs.scene_centre[s] if vs.own_dots[s] is not None else np.zeros(3)
        m.cam_pos[vs.cam_ids[s]] = cam_pos[s] - delta
        m.cam_quat[vs.cam_ids[s]] = mat_to_quat(cam_rot[s] @ _CV_TO_MJ)
    mujoco.mj_forward(m, d)


def _expected_targets(cfg, row, s: int, p_cmd: np.ndarray, r_cmd: np.ndarray, lens: str) -> list:
    """The database targets camera ``s`` expects, seen from the commanded pose with the
    nominal camera mount (the controller's belief): its own, and the opposite one
    where the paper's pattern makes it a candidate."""
    bel_pos = p_cmd + r_cmd @ P.CAM_POS[s]
    bel_rot = r_cmd @ P.CAM_ROT
    expected = []
    if bool(row.has_rec[s]):
        own_view = [np.asarray(x) for x in row.target[s]]
        expected.append(PL.expected_from_world(_dots(own_view), bel_pos, bel_rot, lens,
                                               float(np.linalg.norm(own_view[0] - p_cmd)), "own"))
        if cfg.target_pattern == "paper" and bool(row.opposite_ok[s]):
            opp_view = [np.asarray(x) for x in row.opposite[s]]
            expected.append(PL.expected_from_world(_dots(opp_view), bel_pos, bel_rot, lens,
                                                   float(np.linalg.norm(opp_view[0] - p_cmd)), "opposite"))
    return expected


def _own_truth(row, s: int, cam_pos: np.ndarray, cam_rot: np.ndarray, own_true: np.ndarray, lens: str,
               width: int, height: int):
    """Truth of camera ``s``'s own target (statistics only): position and angles in the
    true camera frame, and whether all its dots are in view.

    Returns:
        ``(t_cam, tang, in_view)``.
    """
    t_cam = cam_rot.T @ (own_true - cam_pos)
    n_cam = cam_rot.T @ np.asarray(row.target[s][3])
    u_cam = cam_rot.T @ np.asarray(row.target[s][1])
    tang = np.asarray(N.target_angles(jnp.asarray(n_cam), jnp.asarray(u_cam)))
    dots_true = _dots([own_true, row.target[s][1], row.target[s][2]])
    px, z = project_world(dots_true, cam_pos, cam_rot, N.intrinsics(lens))
    facing = float(np.dot(np.asarray(row.target[s][3]), cam_pos - own_true)) > 0
    in_view = bool(row.has_rec[s]) and facing and bool(np.all(z > 0)) and bool(
        np.all((px >= IN_VIEW_MARGIN_PX).all(axis=1) & (px[:, 0] <= width - 1 - IN_VIEW_MARGIN_PX)
               & (px[:, 1] <= height - 1 - IN_VIEW_MARGIN_PX)))
    return t_cam, tang, in_view


def _controller_input(out: dict):
    """Pack both cameras' results as the controller's ``(Selection, ImageObservation)``."""
    f32 = np.float32
    det = np.array(out["det"])
    obs = N.ImageObservation(
        in_view=np.array(out["in_view"]), exposure=np.ones(2, f32), lit=det, bled=np.zeros(2, bool),
        detected=det, position=np.array(out["pos"], f32), angles=np.array(out["ang"], f32),
        p_lit=np.ones(2, f32), p_bleed=np.zeros(2, f32), true_position=np.array(out["tpos"], f32),
        true_angles=np.array(out["tang"], f32), position_sigma=np.zeros((2, 3), f32))
    found = np.array(out["found"])
    sels = N.Selection(found=found, index=np.array(out["index"], np.int32),
                       n_found=found.astype(np.int32), n_detected=found.astype(np.int32), obs=obs)
    return sels, obs


def _sense(vs: VisionScene, cfg, row, st, tp, cams, own_true, rng, width, height,
           records=None, lamps=None):
    """Render both cameras, run the pipeline, and pack the result as the controller's input
    (``lamps``: the episode's lamp outputs, (2, LIGHTS_PER_HOUSING); None: all working)."""
    lens = vs.scene.lens
    own_true = np.asarray(own_true, float)
    _place_cameras(vs, tp, cams, own_true, lamps)
    frames = _render(vs, width, height)
    cam_pos, cam_rot = (np.asarray(x, float) for x in cams)
    p_cmd, r_cmd = np.asarray(st.p_cmd, float), np.asarray(tp.r_cmd, float)
    out = {k: [] for k in ("found", "index", "pos", "ang", "det", "tpos", "tang", "in_view")}
    for s in range(2):
        expected = _expected_targets(cfg, row, s, p_cmd, r_cmd, lens)
        image = ccd.expose(frames[s], rng=rng)
        res = PL.estimate_pose(image, lens=lens, expected=expected or None)
        chosen = res.patterns[res.chosen] if res.ok and res.chosen >= 0 else None
        name = expected[chosen.expected_index].name if (chosen is not None and expected
                                                        and chosen.expected_index >= 0) else ""
        found = bool(res.ok and bool(row.has_rec[s]))
        index = 0 if name == "own" else (1 if found else -1)
        t_cam, tang, in_view = _own_truth(row, s, cam_pos[s], cam_rot[s], own_true[s], lens, width, height)
        out["found"].append(found)
        out["index"].append(index)
        out["pos"].append(res.position if found else np.zeros(3))
        out["ang"].append(res.angles[0] if found else np.zeros(3))
        out["det"].append(found and index == 0)
        out["tpos"].append(t_cam)
        out["tang"].append(tang)
        out["in_view"].append(in_view)
        if records is not None:
            records.append(ImageRecord(int(st.tick), "lr"[s], image, res, t_cam,
                                       float(st.range_m) / IN, float(tp.intensity)))
    return _controller_input(out)


def vision_approach(runner, cfg, params_one, seed_words, shadows=False, width=C.IMAGE_WIDTH_PX,
                    height=C.IMAGE_HEIGHT_PX, records=None, decide_with: str = "vision"):
    """One episode's approach and search with rendered images.

    Args:
        runner: The :class:`asal_batch.runner.Runner` (install table, camera params).
        cfg: Study-point :class:`~asal_batch.episode.EpisodeConfig`.
        params_one: The episode's :class:`~asal_batch.episode.EpisodeParams` (unbatched).
        seed_words: Integers seeding the CCD noise (seed, point, episode, attempt).
        shadows: Render the lights' shadows.
        width: Image width [px].
        height: Image height [px].
        records: Optional list that receives an :class:`ImageRecord` per camera image.
        decide_with: ``"vision"``: the controller gets the pipeline's estimates;
            ``"noise"``: it gets the statistical model's (the batch runs' sensor),
            while the images are still rendered and processed for the record.

    Returns:
        The final :class:`~asal_batch.guidance.procedure.ApproachState`.
    """
    if decide_with not in ("vision", "noise"):
        raise ValueError(f"decide_with {decide_with!r} is not 'vision' or 'noise'")
    fns = _fns()
    knobs = cfg.knobs()
    table = runner.table
    row = jax.tree.map(lambda x: np.asarray(x[int(params_one.install)]), runner.table_np)
    number = int(runner.table_np.number[int(params_one.install)])
    vs = vision_scene(runner.plan, number, cfg.lens, float(cfg.gravity_scale), shadows)
    _set_fabrication(vs, row, np.asarray(params_one.dot_offsets), np.asarray(params_one.mask_shift))
    st, keys = fns["init"](table, knobs, params_one)
    for t in range(P.APPROACH_TICKS):
        if not bool(P.approach_active(st)):
            break
        tp, cams, own = fns["pose"](table, knobs, params_one, st, keys[t])
        rng = np.random.default_rng([*map(int, seed_words), t])
        sels, owns = _sense(vs, cfg, row, st, tp, cams, own, rng, width, height,
                            records, np.asarray(params_one.lamps))
        if decide_with == "noise":
            sels, owns = fns["noise"](table, knobs, runner.noise_params, params_one, tp)
        st = fns["decide"](table, knobs, runner.noise_params, params_one, st, tp, sels, owns)
    return fns["finish"](st)


def vision_approach_batch(runner, cfg, params, seed: int, point: int, attempt: int = 0, shadows: bool = False,
                          progress=None, records=None):
    """:func:`vision_approach` for every episode of a batch, stacked like the jitted batch.

    Args:
        runner: The Runner.
        cfg: Study-point configuration.
        params: Batched episode parameters.
        seed: Study seed.
        point: Study point.
        attempt: Attempt number (fresh CCD noise on a retry).
        shadows: Render shadows.
        progress: Optional callable ``progress()`` after each episode.
        records: Optional dict episode -> list of :class:`ImageRecord`.

    Returns:
        Batched :class:`~asal_batch.guidance.procedure.ApproachState`.
    """
    n = int(np.asarray(params.install).shape[0])
    states = []
    for i in range(n):
        p1 = jax.tree.map(lambda x: x[i], params)
        ep = int(p1.episode)
        rec = None
        if records is not None:
            rec = records.setdefault(ep, [])
        n0 = len(rec) if rec is not None else 0
        states.append(vision_approach(runner, cfg, p1, (seed, point, ep, attempt), shadows=shadows, records=rec))
        for r in (rec[n0:] if rec is not None else ()):
            r.attempt = attempt
        if progress is not None:
            progress()
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)




@dataclasses.dataclass
class VisionSensor:
    """The rendered camera sensor of :meth:`asal_batch.runner.Runner.run_batch` (one episode at a time).

    Attributes:
        shadows: Render the lights' shadows (slower).
        progress: Optional callable ``progress()`` after each episode's approach.
        records: Optional dict episode -> list of :class:`ImageRecord` (replay).
    """

    shadows: bool = False
    progress: Callable[[], None] | None = None
    records: dict | None = None
    #: Retries re-run only the aborted episodes (rendering costs per episode).
    retries_subset: ClassVar[bool] = True
    #: Grasp batches are padded to a multiple of this (one grasp compile).
    grasp_batch: ClassVar[int] = VISION_GRASP_BATCH

    def approach(self, runner, cfg, params, seed: int, point: int, attempt: int = 0):
        """Approach and search of a batch with rendered images (:func:`vision_approach_batch`).

        Args:
            runner: The :class:`asal_batch.runner.Runner`.
            cfg: Study-point configuration.
            params: Batched episode parameters.
            seed: Study seed.
            point: Study point.
            attempt: Attempt number (fresh CCD noise on a retry).

        Returns:
            Batched :class:`~asal_batch.guidance.procedure.ApproachState`.
        """
        return vision_approach_batch(runner, cfg, params, seed, point, attempt=attempt, shadows=self.shadows,
                                     progress=self.progress, records=self.records)
