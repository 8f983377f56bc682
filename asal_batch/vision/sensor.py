"""The ``vision`` sensor: installation episodes whose camera images are rendered.

The batch runs trust the statistical camera model (:mod:`asal_batch.sensing.noise`).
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
3. The housing lights are set to the image's intensity; the frame is rendered as
   radiance (bracketed when it saturates, :func:`asal_batch.vision.render.render_radiance`),
   exposed through the CCD model with noise seeded from (seed, point, episode,
   attempt, tick, camera), and processed by the pipeline with the database
   expectations the controller has (nominal targets, seen from the commanded pose).
4. The pipeline's answer -- pose of the chosen target, or a failure status --
   becomes the controller's input for :func:`~asal_batch.guidance.procedure.tick_decide`.

The grasp that follows is the C-engine plant of the batch runs, batched over the
episodes. :func:`run_vision_episodes` returns the same outcome table as
:func:`asal_batch.runner.run_episodes`; :func:`matched_comparison` runs the same
installations with both sensors.

What the rendered path leaves out (a choice, for speed): shadows (the noise
model's ``shadow_scale`` bias has no counterpart here unless ``shadows=True``).
The fabrication errors are the episode's own: each dot of a target is moved by
its drawn placement error plus the mask shift, the draws from which the
statistical sensor takes its ``fab_bias`` and ``fab_shape``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import xml.etree.ElementTree as ET
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from asal_batch import constants as C  # noqa: E402
from asal_batch.guidance import procedure as P  # noqa: E402
from asal_batch.vision.render import (  # noqa: E402
    bracketed_radiance,
    displace_target,
    housing_lights,
    offscreen_renderer,
    picture_option,
    scale_lights,
    target_geoms,
)
from asal_batch import sensing as noise_model  # noqa: E402

IN = C.INCH
#: Margin a dot must keep from the image border to count as in view [px]. choice:
#: the pipeline needs the whole dot to centroid it.
IN_VIEW_MARGIN_PX = 4.0
#: MuJoCo camera axes from OpenCV axes: x right, y up, z backward.
_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- jitted pieces
@functools.lru_cache(maxsize=1)
def _fns():
    """Jitted single-episode pieces of the approach (compiled once per process)."""

    def init(table, knobs, params):
        row = jax.tree.map(lambda x: x[params.install], table)
        return P.approach_init(knobs, row), P.approach_keys(params)

    def pose(table, knobs, params, st, key):
        row = jax.tree.map(lambda x: x[params.install], table)
        tp = P.tick_pose(knobs, params, st, key)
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
    import mujoco

    from asal_batch.vision.scene import build_install_scene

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


def _quat(rot: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).reshape(9))
    return q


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
    return c + noise_model.DOT_UV[:, :1] * u + noise_model.DOT_UV[:, 1:] * v


def _project(points, cam_pos, cam_rot, k):
    p = (np.asarray(points) - cam_pos) @ cam_rot
    z = p[:, 2]
    return np.stack([k[0, 0] * p[:, 0] / z + k[0, 2], k[1, 1] * p[:, 1] / z + k[1, 2]], axis=1), z


class ImageRecord:
    """What one camera saw at one tick (for replay): image, pipeline result, truth."""

    def __init__(self, tick, side, image, result, truth_cam, range_in, intensity):
        self.tick, self.side, self.image, self.result = tick, side, image, result
        self.truth_cam, self.range_in, self.intensity = truth_cam, range_in, intensity
        self.attempt = 0


def _sense(vs: VisionScene, cfg, row, st, tp, cams, own_true, rng, width, height,
           records=None):
    """Render both cameras, run the pipeline, and pack the result as the controller's input."""
    import mujoco

    from asal_batch.vision import ccd
    from asal_batch.vision import pipeline as PL

    m, d = vs.model, vs.data
    lens = vs.scene.lens
    kmat = PL.camera_matrix(lens)
    # The end-effector (and its lights) at the true tool pose.
    d.mocap_pos[0] = np.asarray(tp.p_true)
    d.mocap_quat[0] = _quat(np.asarray(tp.r_true))
    intensity = float(tp.intensity)
    scale_lights(m, vs.light_base, intensity, [lid for ids in vs.light_ids for lid in ids])
    cam_pos, cam_rot = (np.asarray(x, float) for x in cams)
    own_true = np.asarray(own_true, float)
    for s in range(2):
        # Structural offsets of the target applied to the camera, oppositely.
        delta = own_true[s] - vs.scene_centre[s] if vs.own_dots[s] is not None else np.zeros(3)
        m.cam_pos[vs.cam_ids[s]] = cam_pos[s] - delta
        m.cam_quat[vs.cam_ids[s]] = _quat(cam_rot[s] @ _CV_TO_MJ)
    mujoco.mj_forward(m, d)
    frames = _render(vs, width, height)

    # The controller's belief: commanded pose, nominal camera mount, database targets.
    p_cmd, r_cmd = np.asarray(st.p_cmd, float), np.asarray(tp.r_cmd, float)
    out = {k: [] for k in ("found", "index", "pos", "ang", "det", "tpos", "tang", "in_view")}
    for s in range(2):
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
        image = ccd.expose(frames[s], rng=rng)
        res = PL.estimate_pose(image, lens=lens, expected=expected or None)
        chosen = res.patterns[res.chosen] if res.ok and res.chosen >= 0 else None
        name = expected[chosen.expected_index].name if (chosen is not None and expected
                                                        and chosen.expected_index >= 0) else ""
        found = bool(res.ok and bool(row.has_rec[s]))
        index = 0 if name == "own" else (1 if found else -1)
        # Truth of the own target in the true camera frame (statistics only).
        t_cam = cam_rot[s].T @ (own_true[s] - cam_pos[s])
        n_cam = cam_rot[s].T @ np.asarray(row.target[s][3])
        u_cam = cam_rot[s].T @ np.asarray(row.target[s][1])
        tang = np.asarray(noise_model.target_angles(jnp.asarray(n_cam), jnp.asarray(u_cam)))
        dots_true = _dots([own_true[s], row.target[s][1], row.target[s][2]])
        px, z = _project(dots_true, cam_pos[s], cam_rot[s], kmat)
        facing = float(np.dot(np.asarray(row.target[s][3]), cam_pos[s] - own_true[s])) > 0
        in_view = bool(row.has_rec[s]) and facing and bool(np.all(z > 0)) and bool(
            np.all((px >= IN_VIEW_MARGIN_PX).all(axis=1) & (px[:, 0] <= width - 1 - IN_VIEW_MARGIN_PX)
                   & (px[:, 1] <= height - 1 - IN_VIEW_MARGIN_PX)))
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
                                       float(st.range_m) / IN, intensity))
    f32 = np.float32
    det = np.array(out["det"])
    obs = noise_model.ImageObservation(
        in_view=np.array(out["in_view"]), exposure=np.ones(2, f32), lit=det, bled=np.zeros(2, bool),
        detected=det, position=np.array(out["pos"], f32), angles=np.array(out["ang"], f32),
        p_lit=np.ones(2, f32), p_bleed=np.zeros(2, f32), true_position=np.array(out["tpos"], f32),
        true_angles=np.array(out["tang"], f32), position_sigma=np.zeros((2, 3), f32))
    found = np.array(out["found"])
    sels = noise_model.Selection(found=found, index=np.array(out["index"], np.int32),
                                 n_found=found.astype(np.int32), n_detected=found.astype(np.int32), obs=obs)
    return sels, obs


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
                            records)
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


def run_vision_episodes(plan, cfg, installs, episodes_per_install: int, seed: int = 0, point: int = 0,
                        backend: str = "mujoco", shadows: bool = False, runner=None, progress=None,
                        records=None, batch_size: int | None = None) -> pd.DataFrame:
    """Episodes with the rendered ``vision`` sensor, as :func:`asal_batch.runner.run_episodes`.

    Same episode numbering, draws and outcome columns as the batch runs, so row
    ``k`` of both tables is the same installation seen by two sensors.

    Args:
        plan: The assembly plan.
        cfg: Study-point configuration.
        installs: Install numbers (1-based).
        episodes_per_install: Episodes per install.
        seed: Study seed.
        point: Study point.
        backend: Grasp plant, ``"mujoco"`` (C engine, default) or ``"mjx"``.
        shadows: Render shadows (slower).
        runner: Reuse a Runner.
        progress: Optional callable ``progress(n_done, n_total)`` per episode.
        records: Optional dict episode -> list of :class:`ImageRecord` (replay).
        batch_size: Episodes per batch (default
            :data:`asal_batch.runner.VISION_GRASP_BATCH`, the padded grasp size).

    Returns:
        The outcome table with an added ``sensor`` column (``"vision"``).
    """
    from asal_batch.runner import VISION_GRASP_BATCH, Runner

    runner = runner or Runner(plan)
    batch_size = batch_size or VISION_GRASP_BATCH
    rows = np.array([n - 1 for n in installs], np.int32)
    inst = np.repeat(rows, episodes_per_install)
    eps = np.arange(len(inst), dtype=np.int32)
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(done[0], len(inst))

    frames = []
    for start in range(0, len(inst), batch_size):
        sl = slice(start, start + batch_size)
        df = runner.run_batch(cfg, inst[sl], eps[sl], seed, point, backend, sensor="vision",
                              vision_options={"shadows": shadows, "progress": tick, "records": records})
        frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    out["sensor"] = "vision"
    return out


# ----------------------------------------------------------------------------- replay output
def write_replay(records: list, out_dir: str | os.PathLike, fps: float = 2.0) -> list[str]:
    """Write an episode's camera images with the detected dots and pose drawn on them.

    Args:
        records: The episode's :class:`ImageRecord` list.
        out_dir: Directory (created).
        fps: Frame rate of the animated GIF.

    Returns:
        Paths written (one PNG per tick with both cameras side by side, and ``episode.gif``).
    """
    import cv2
    from PIL import Image

    from asal_batch.vision import pipeline as PL

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_tick: dict[tuple[int, int], dict] = {}
    for r in records:
        by_tick.setdefault((r.attempt, r.tick), {})[r.side] = r
    paths, frames = [], []
    for a, t in sorted(by_tick):
        tiles = []
        for side in "lr":
            r = by_tick[(a, t)].get(side)
            if r is None:
                continue
            img = PL.annotate(r.image, r.result)
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
            label = f"attempt {a + 1} tick {t} cam {side} range {r.range_in:.2f} in light {r.intensity:.2f}: {r.result.status}"
            if r.result.ok:
                err = (r.result.position - r.truth_cam) / IN
                label += f" err [{err[0]:+.3f} {err[1]:+.3f} {err[2]:+.3f}] in"
            cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
            tiles.append(img)
        both = np.concatenate(tiles, axis=1) if len(tiles) > 1 else tiles[0]
        path = out / f"attempt{a + 1}_tick_{t:02d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(both, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        paths.append(str(path))
        frames.append(Image.fromarray(both))
    if frames:
        gif = out / "episode.gif"
        frames[0].save(gif, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
        paths.append(str(gif))
    return paths


# ----------------------------------------------------------------------------- matched comparison
#: Installs per scenario and episodes per install of the matched comparison. choice:
#: 13 installs x 4 episodes x 4 scenarios = 208 installations (the issue asks >= 200).
MATCHED_INSTALLS_PER_SCENARIO = 13
MATCHED_EPISODES = 4


def matched_installs(plan, per_scenario: int) -> list[int]:
    """Install numbers spread over the script, ``per_scenario`` of each scenario."""
    from asal_batch.truss.script import Scenario

    out = []
    for sc in Scenario:
        nums = [ins.number for ins in plan.installs if ins.scenario == sc]
        if not nums:
            continue
        idx = np.unique(np.linspace(0, len(nums) - 1, min(per_scenario, len(nums))).round().astype(int))
        out += [nums[i] for i in idx]
    return sorted(out)


def _agreement_rows(both: pd.DataFrame) -> pd.DataFrame:
    from asal_batch.study.summary import wilson_interval

    rows = []
    groups = [("all", both)] + [(sc, g) for sc, g in both.groupby("scenario")]
    for name, g in groups:
        row = {"scenario": name}
        rates = {}
        for sensor, h in g.groupby("sensor"):
            k, n = int(h.success.sum()), len(h)
            lo, hi = wilson_interval(k, n)
            rates[sensor] = (k / n, lo, hi)
            row.update({f"{sensor}_n": n, f"{sensor}_success": k / n, f"{sensor}_lo": lo, f"{sensor}_hi": hi})
        if len(rates) == 2:
            (a, alo, ahi), (b, blo, bhi) = rates["noise"], rates["vision"]
            row["agree"] = bool(blo - 1e-12 <= a <= bhi + 1e-12 and alo - 1e-12 <= b <= ahi + 1e-12)
        rows.append(row)
    return pd.DataFrame(rows)


def matched_comparison(out_dir, quick: bool = False, seed: int = 0, cfg=None, plan=None,
                       progress: bool = True) -> str:
    """The same installations with the rendered vision sensor and the statistical one.

    Both sensors run the same episodes (same draws from seed, point 0 and the
    episode index; the same controller; the C-engine grasp plant), so differences
    come from the sensors alone. Writes ``matched_episodes.csv`` (one row per
    episode and sensor), ``matched.csv`` / ``matched.md`` (success with 95 % Wilson
    intervals per scenario, failure causes, agreement) and ``matched_performance.md``
    in ``out_dir``.

    Args:
        out_dir: Report directory.
        quick: One install per scenario, one episode (a smoke run).
        seed: Study seed.
        cfg: Configuration (the paper's laboratory by default).
        plan: Assembly plan (the packaged one by default).
        progress: Show a progress bar on stderr.

    Returns:
        The Markdown section of the report.
    """
    import sys
    import time

    import tqdm

    from asal_batch.episode import EpisodeConfig
    from asal_batch.runner import VISION_GRASP_BATCH, Runner, run_episodes
    from asal_batch.tables import markdown_table
    from asal_batch.study.summary import wilson_interval
    from asal_batch.truss.script import load_plan

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg or EpisodeConfig()
    plan = plan or load_plan(gravity_scale=cfg.gravity_scale)
    per, eps = (1, 1) if quick else (MATCHED_INSTALLS_PER_SCENARIO, MATCHED_EPISODES)
    installs = matched_installs(plan, per)
    runner = Runner(plan)
    n = len(installs) * eps
    bar = tqdm.tqdm(total=n, desc="matched: vision", unit="ep", file=sys.stderr, disable=not progress or None)
    records: dict = {}
    t0 = time.perf_counter()
    dv = run_vision_episodes(plan, cfg, installs, eps, seed=seed, runner=runner, records=records,
                             progress=lambda k, total: bar.update(k - bar.n))
    t_vision = time.perf_counter() - t0
    bar.close()
    n_images = sum(len(v) for v in records.values())
    records.clear()
    t0 = time.perf_counter()
    # Batches of the rendered path's grasp size: both sensors share the plant's compile.
    dn = run_episodes(plan, cfg, installs, eps, seed=seed, backend="mujoco", batch_size=VISION_GRASP_BATCH,
                      runner=runner)
    t_noise = time.perf_counter() - t0
    dn["sensor"] = "noise"
    both = pd.concat([dn, dv], ignore_index=True)
    both.to_csv(out / "matched_episodes.csv", index=False)
    agree = _agreement_rows(both)
    agree.to_csv(out / "matched.csv", index=False)
    causes = both.groupby(["sensor", "failure"]).size().unstack(0, fill_value=0)
    same = (dn.success.values == dv.success.values).mean()
    err_cols = [f"capture_err_{a}_{s}_in" for a in "xyz" for s in "lr"]
    diff = (dv[err_cols].values - dn[err_cols].values)
    lines = ["## Matched comparison: rendered vision sensor against the statistical model", "",
             f"{len(installs)} installs ({', '.join(map(str, installs))}) x {eps} episodes = {n} installations "
             f"per sensor, seed {seed}, the paper's laboratory configuration"
             + (" (quick: a smoke run, too small to compare rates)" if quick else "") + ".",
             "Same draws, same controller, same C-engine grasp plant; only the camera sensor differs.", "",
             "| scenario | noise success | 95 % CI | vision success | 95 % CI | agree |", "|---|---|---|---|---|---|"]
    for _, r in agree.iterrows():
        lines.append(f"| {r.scenario} | {r.noise_success:.3f} ({int(r.noise_n)}) | [{r.noise_lo:.3f}, {r.noise_hi:.3f}] "
                     f"| {r.vision_success:.3f} ({int(r.vision_n)}) | [{r.vision_lo:.3f}, {r.vision_hi:.3f}] "
                     f"| {'yes' if r.get('agree', False) else 'NO'} |")
    lines += ["", "Agree: each sensor's success rate lies inside the other's 95 % Wilson interval.", "",
              "Failure causes (episodes):", "", markdown_table(causes.reset_index()), "",
              "Operator interventions and robot time per installation (mean):", "",
              markdown_table(both.groupby("sensor")[["interventions_confirm", "interventions_manual_id",
                                                "interventions_assist", "interventions_abort", "images",
                                                "robot_time_s"]].mean().round(3).reset_index()), "",
              f"Same outcome in {100 * same:.1f} % of the {n} installation pairs. Capture error, vision minus noise, "
              f"per axis: mean |difference| X {np.nanmean(np.abs(diff[:, :2])):.3f}, "
              f"Y {np.nanmean(np.abs(diff[:, 2:4])):.3f}, Z {np.nanmean(np.abs(diff[:, 4:])):.3f} in.", ""]
    k_v, k_n = int(dv.success.sum()), int(dn.success.sum())
    lo_v, hi_v = wilson_interval(k_v, n)
    lines += [f"Images: {n_images} rendered and processed in {t_vision:.1f} s: {n_images / max(t_vision, 1e-9):.2f} "
              f"images/s, {60 * n / max(t_vision, 1e-9):.1f} episodes/min with the vision sensor "
              f"(the statistical sensor: {n} episodes in {t_noise:.1f} s on the same C-engine plant). "
              f"Vision success {k_v}/{n} [{lo_v:.3f}, {hi_v:.3f}]; noise {k_n}/{n}.", ""]
    text = "\n".join(lines)
    (out / "matched.md").write_text(text + "\n", encoding="utf-8")
    return text
