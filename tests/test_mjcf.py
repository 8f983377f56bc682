"""MJCF hardware and the install scene builder, measured on the compiled models."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch.vision.scene import build_install_scene, measure_capture_zone

# Paper §3, typed here on purpose: the compiled hardware must match the
# paper, not merely the constants it was built from.
PAPER_IN = {
    "tip_clearance": 1.75,
    "groove_diameter": 0.75,
    "jaw_length": 1.25,
    "chamfer_x": 0.3,
    "chamfer_z": 0.3,
    "groove_width": 0.5,
    "margin_z_contact": 0.5,
    "margin_z": 0.8,
    "margin_x_contact": 0.25,
    "margin_x": 0.55,
    "margin_y": 0.25,
}
TOL_IN = 0.01


@pytest.fixture(scope="module")
def scene5(plan):
    scene = build_install_scene(plan, 5)
    model, data = scene.compile()
    return scene, model, data


@pytest.mark.parametrize("finger_joints", [True, False])
@pytest.mark.parametrize("side", ["l", "r"])
def test_capture_zone_matches_paper(plan, side, finger_joints):
    model, data = build_install_scene(plan, 5, finger_joints=finger_joints).compile()
    got = measure_capture_zone(model, data, side)
    for key, want in PAPER_IN.items():
        assert abs(got[key] - want) <= TOL_IN, f"{key}: model {got[key]:.4f} in, paper {want} in"
    assert abs(got["palm_gap"]) <= TOL_IN
    assert got["chamfer_gap"] <= TOL_IN


def test_capture_zone_detects_a_changed_finger(plan):
    """The measurement reads the model: widening a jaw changes the measured clearance."""
    model, data = build_install_scene(plan, 5).compile()
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "jaw_l_upper")
    model.geom_size[gid][2] -= 0.1 * C.INCH  # thinner jaw -> inner face moves up
    mujoco.mj_forward(model, data)
    assert measure_capture_zone(model, data, "l")["tip_clearance"] == pytest.approx(1.85, abs=1e-6)


def test_every_scene_compiles_and_loads_in_mjx(plan):
    from mujoco import mjx

    for ins in plan.installs:
        for fj in (True, False):
            scene = build_install_scene(plan, ins.number, finger_joints=fj)
            model, data = scene.compile()
            assert np.all(np.isfinite(data.qpos))
            mjx.put_model(model)
            # Explicit pairs only: nothing else may collide.
            assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
            assert model.npair == 4 * len(scene.receptacle_sides) + 4 * len(scene.obstacles)


def test_only_explicit_pairs_when_obstacles_off(plan):
    model, _ = build_install_scene(plan, 60, obstacle_pairs=False).compile()
    assert model.npair == 8


@pytest.mark.parametrize("number", [5, 8, 26])
def test_movable_receptacle_static_sag_matches_deflection_model(plan, number):
    """Let the compiled movable receptacle settle from the undeflected pose under
    gravity: it must come to rest at the frame model's sag (within 1 %)."""
    scene = build_install_scene(plan, number)
    assert scene.movable is not None
    model, data = scene.compile()
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"groove_{scene.movable.side}")
    hinge_adr = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                 for n in ("movable_hinge0", "movable_hinge1", "movable_slide")]
    data.qpos[hinge_adr] = 0.0
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    nominal = data.site_xpos[site].copy()
    for _ in range(4000):
        mujoco.mj_step(model, data)
    settled = data.site_xpos[site] - nominal
    sag = scene.movable.sag
    assert np.linalg.norm(sag) > 0.25 * C.INCH  # a real sag, not a trivial one
    assert np.linalg.norm(settled - sag) <= 0.01 * np.linalg.norm(sag)


def test_movable_receptacle_sweeps_an_arc_about_its_pivot(plan):
    """Pulled sideways, the movable groove stays at its distance from the pivot."""
    scene = build_install_scene(plan, 8)
    model, data = scene.compile()
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"groove_{scene.movable.side}")
    r0 = np.linalg.norm(data.site_xpos[site] - scene.movable.pivot)
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "movable_hinge0")]
    data.qpos[adr] += 0.05
    mujoco.mj_forward(model, data)
    r1 = np.linalg.norm(data.site_xpos[site] - scene.movable.pivot)
    moved = np.linalg.norm(data.site_xpos[site] - scene.to_local(plan.truss.receptacle(
        plan[8].strut, scene.movable.node).groove_centre))
    assert abs(r1 - r0) < 1e-6 and moved > 0.05


def test_orbit_scene_has_no_sag(plan):
    scene = build_install_scene(plan, 5, gravity_scale=0.0)
    model, data = scene.compile()
    assert scene.movable is None
    assert np.allclose(model.opt.gravity, 0.0)


def test_cameras_wrist_sensor_and_crossfire(scene5):
    scene, model, data = scene5
    ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ee")
    wrist = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "wrist")
    r, p = data.xmat[ee].reshape(3, 3), data.xpos[ee]
    for side, sign in (("l", 1.0), ("r", -1.0)):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"cam_{side}")
        assert model.cam_fovy[cid] == pytest.approx(C.fovy_deg("12mm"), abs=1e-6)
        cam = r.T @ (data.cam_xpos[cid] - p)
        want = np.array([-C.CAMERA_SETBACK_IN * C.INCH, sign * C.CAMERA_Y, C.CAMERA_HEIGHT_IN * C.INCH])
        assert np.allclose(cam, want, atol=0.01 * C.INCH)
        # Looks along tool +X.
        axis = r.T @ (-data.cam_xmat[cid].reshape(3, 3)[:, 2])
        assert np.allclose(axis, [1, 0, 0], atol=1e-9)
        # Cross-fire beam crosses the throat at the capture centre, along Z.
        e = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"xfire_{side}_emit")
        k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"xfire_{side}_recv")
        mid = r.T @ (0.5 * (data.site_xpos[e] + data.site_xpos[k]) - p)
        assert np.allclose(mid, [0, sign * C.END_EFFECTOR_LENGTH / 2, 0], atol=1e-6)
        lights = [i for i in range(model.nlight)
                  if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_LIGHT, i).startswith(f"light_{side}")]
        assert len(lights) == C.LIGHTS_PER_HOUSING
    # The wrist F/T site is on a body jointed to the mocap wrist (DEVELOPERS.md).
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "wrist_ft")
    body = model.site_bodyid[sid]
    assert model.body_parentid[body] == wrist and model.body_mocapid[wrist] >= 0
    assert model.body_jntnum[body] >= 1
    assert {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) for i in range(model.nsensor)} >= {
        "wrist_force", "wrist_torque"}


def test_six_mm_lens_has_wider_field(plan):
    model, _ = build_install_scene(plan, 5, lens="6mm").compile()
    assert model.cam_fovy[0] == pytest.approx(2 * math.degrees(math.atan(3.3 / 6.0)), abs=1e-6)
    with pytest.raises(ValueError, match="lens"):
        build_install_scene(plan, 5, lens="8mm")


def test_roll_compliance_reads_on_the_wrist_sensor(scene5):
    """A vertical load at one finger pair rolls the wrist and shows as torque about X."""
    scene, model, data = scene5
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ee")
    r = data.xmat[ee].reshape(3, 3)
    point = data.xpos[ee] + r @ np.array([0.0, C.END_EFFECTOR_LENGTH / 2, 0.0])
    force = r @ np.array([0.0, 0.0, 20.0])
    for _ in range(1500):
        # A Cartesian load (xfrc_applied acts at the body's centre of mass), so the
        # sensor's interaction force sees it.
        data.xfrc_applied[ee, :3] = force
        data.xfrc_applied[ee, 3:] = np.cross(point - data.xipos[ee], force)
        mujoco.mj_step(model, data)
    roll = data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "ee_roll")]]
    torque = data.sensordata[model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "wrist_torque")]:][:3]
    expected = 20.0 * C.END_EFFECTOR_LENGTH / 2
    from asal_batch.vision.scene import EE_ROLL_STIFFNESS

    assert roll > 0 and abs(roll * EE_ROLL_STIFFNESS - expected) < 0.05 * expected
    assert abs(abs(torque[0]) - expected) < 0.05 * expected


def test_pyproject_ships_every_package_and_the_mjcf_parts():
    """pyproject.toml lists the packages (mjcf/ is mapped into the package as asal_batch.mjcf),
    so a new subpackage must be listed too, or a non-editable install leaves it out."""
    import tomllib
    from pathlib import Path

    from asal_batch.vision.scene import mjcf_dir

    root = Path(__file__).resolve().parents[1]
    tool = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    # Every folder that holds code or data (truss/data holds the assembly script).
    found = {".".join(p.relative_to(root).parent.parts) for p in (root / "asal_batch").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and not p.name.endswith(".egg-info")}
    assert set(tool["packages"]) == found | {"asal_batch.mjcf"}
    src = root / tool["package-dir"]["asal_batch.mjcf"]
    assert sorted(p.name for p in src.glob("*.xml")) == sorted(p.name for p in mjcf_dir().glob("*.xml"))
