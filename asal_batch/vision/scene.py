"""Compose one install's local MuJoCo scene from the truss data and mjcf/ parts.

The scene is expressed in the install frame: the strut's nominal goal tool frame
(origin midway between the two receptacle grooves, axes tool X, Y, Z; see
:mod:`asal_batch.truss.geometry`). Gravity points along the base frame's -z
rotated into it and scaled by ``gravity_scale``.

What it holds:

* the install's receptacle nodes, each with all its receptacles and targets (the
  targets of a node's other receptacles are what the paper's §7 wrong-target
  hazard is about), at their deflected positions;
* for two-receptacle installs with a compliant node, that node as the *movable
  receptacle*: a body on two hinges at the pivot (its most firmly held installed
  neighbour) whose stiffness is the frame model's compliance at the groove and
  whose spring rest angles make its static sag equal the deflection model's;
* the pre-installed struts at both nodes, as capsules (obstacles);
* the end-effector (mjcf/end_effector.xml) on a mocap wrist (the position
  controlled robot), at the VAP by default, with a compliant wrist roll, the
  wrist force-torque sensor, cross-fire sites, two cameras and five lights each;
* explicit ``<pair>`` contacts only: finger jaws and chamfers against their own
  receptacle's groove, and (optionally) the end-effector's collision proxies
  against the pre-installed struts. Nothing else collides, which is what keeps
  MJX fast (8 explicit pairs step about ten times faster than all 41 candidate pairs).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from asal_batch import constants as C
from asal_batch.truss.deflection import pivot_compliance
from asal_batch.truss.script import AssemblyPlan, Install

#: Wrist roll compliance of robot plus end-effector [N m/rad]. choice: a 20 N pull
#: on a receptacle 0.89 m from the centre rolls the wrist by about 0.5 deg, the
#: kind of twist the paper's §5.2 relieves with force-torque feedback.
EE_ROLL_STIFFNESS = 2000.0
#: Wrist roll damping [N m s/rad]. choice: well damped within a control step.
EE_ROLL_DAMPING = 200.0
#: Damping ratio of the movable receptacle's pivot hinges. choice.
PIVOT_DAMPING_RATIO = 0.5
#: Stiffness used for a pivot direction the frame model finds (numerically) rigid
#: [N m/rad]. choice.
PIVOT_RIGID_STIFFNESS = 1.0e6
#: MuJoCo physics options for the install scene. choice: implicit integration lets
#: the stiff wrist and pivot springs run at 2 ms; few solver iterations (no
#: persistent contacts but the finger pairs).
TIMESTEP = 0.002
SOLVER_ITERATIONS = 8


#: Solver line-search iterations. choice: as many as the solver iterations.
LINE_SEARCH_ITERATIONS = 8
#: Shadow map size of the lights [texels] (used only when shadows are rendered). choice.
SHADOW_MAP_SIZE = 2048
#: Thickness of a retro-reflective dot proud of the mask face [in]. choice: thin
#: against the dot's diameter, so the dot reads as a disc on the mask.
DOT_RELIEF_IN = 0.003
#: Specular colour of a housing lamp as a fraction of its diffuse colour. choice.
LIGHT_SPECULAR_FRACTION = 0.1
#: Position gain of the finger actuators [N/m]. choice.
FINGER_KP = 2000.0
#: Friction of the finger jaws and chamfers on the groove, MuJoCo's five
#: coefficients (tangential, tangential, torsional, rolling, rolling). choice.
FINGER_FRICTION = (0.3, 0.3, 0.005, 0.0001, 0.0001)
#: Radius of the groove sites (group 3, hidden in pictures) [m]. choice.
GROOVE_SITE_SIZE = 0.004
#: Principal inertia of the movable receptacle's pivot body about its centre of
#: mass [kg m^2]. choice: small; the hinges' damping is set from the node mass's
#: inertia about the pivot.
PIVOT_BODY_INERTIA = 0.002


def mjcf_dir() -> Path:
    """Folder of the hand-written MJCF parts.

    ``mjcf/`` at the repository top level ships inside the package as
    ``asal_batch/mjcf`` (``pyproject.toml``); an editable install finds it at
    the repository top level. ``ASAL_BATCH_MJCF`` overrides both.

    Returns:
        The folder holding ``end_effector.xml`` and the other parts.

    Raises:
        FileNotFoundError: Where neither place (nor the override) holds the parts.
    """
    env = os.environ.get("ASAL_BATCH_MJCF")
    if env:
        candidates = [Path(env)]
    else:
        candidates = [Path(str(importlib.resources.files("asal_batch") / "mjcf")),
                      Path(__file__).resolve().parents[2] / "mjcf"]
    for path in candidates:
        if (path / "end_effector.xml").is_file():
            return path
    raise FileNotFoundError(f"MJCF parts not found in {' or '.join(map(str, candidates))}; "
                            "set ASAL_BATCH_MJCF to the repository's mjcf/ folder")


def _load(name: str) -> ET.Element:
    return ET.parse(mjcf_dir() / name).getroot()


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (MuJoCo's convention)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).reshape(-1))
    return q


@dataclasses.dataclass
class MovableInfo:
    """How the movable receptacle is modelled: pivot, hinge axes, springs.

    Attributes:
        node: Truss node id of the movable receptacle.
        pivot_node: Neighbour node the pivot sits at.
        pivot: Pivot position in the install frame [m].
        axes: The two hinge axes and the slide axis along the arm (3, 3).
        stiffness: Hinge stiffness [N m/rad] and slide stiffness [N/m] (3,).
        springref: Spring rest positions (3,) [rad, rad, m].
        q_static: Static equilibrium under the scene's gravity (3,) [rad, rad, m].
        sag: Static groove displacement from the frame model (3,) [m], install frame.
        side: End of the end-effector ("l" or "r") that captures it.
    """

    node: int
    pivot_node: int
    pivot: np.ndarray
    axes: np.ndarray
    stiffness: np.ndarray
    springref: np.ndarray
    q_static: np.ndarray
    sag: np.ndarray
    side: str


@dataclasses.dataclass
class InstallScene:
    """An install's MJCF and what the simulator needs to know about it.

    Attributes:
        xml: The MJCF document.
        install: The resolved install.
        frame_origin: Install-frame origin in the base frame [m].
        frame_rot: Install-frame axes (columns) in the base frame.
        gravity_scale: Gravity scale of the scene.
        lens: Lens key of the cameras.
        movable: Movable-receptacle model, or None.
        receptacle_sides: Which end ("l"/"r") captures which receptacle node.
        obstacles: Names of the obstacle strut geoms.
        wrist_pose: Initial wrist (tool) pose in the install frame (4x4).
    """

    xml: str
    install: Install
    frame_origin: np.ndarray
    frame_rot: np.ndarray
    gravity_scale: float
    lens: str
    movable: MovableInfo | None
    receptacle_sides: dict[str, int]
    obstacles: list[str]
    wrist_pose: np.ndarray

    def to_local(self, p_base: np.ndarray) -> np.ndarray:
        """Base-frame point(s) to the install frame."""
        return (np.asarray(p_base) - self.frame_origin) @ self.frame_rot

    def compile(self):
        """Compile the scene: returns ``(mujoco.MjModel, mujoco.MjData)`` at its keyframe."""
        model = mujoco.MjModel.from_xml_string(self.xml)
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, 0)
        mujoco.mj_forward(model, data)
        return model, data


def _receptacle_geoms(truss, strut: int, node: int, prefix: str, to_local_rot: np.ndarray,
                      node_centre_local: np.ndarray, body_origin_local: np.ndarray,
                      body_rot_local: np.ndarray) -> list[ET.Element]:
    """Geoms of one receptacle with its target, placed in a body's frame."""
    rec = truss.receptacle(strut, node)
    _, rot_s, _, _ = truss.insertion_frame(strut)
    # Receptacle-local axes in the base frame: x = the strut's approach direction,
    # y = receptacle axis, z = x cross y.
    x_axis = rot_s[:, 0]
    y_axis = rec.axis
    rot_rec = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)
    rot_in_body = body_rot_local.T @ (to_local_rot.T @ rot_rec)
    origin_in_body = body_rot_local.T @ (node_centre_local - body_origin_local)
    template = _load("receptacle.xml").find("worldbody/body")
    out = []
    geoms = [copy.deepcopy(g) for g in template.findall("geom")]
    # Retro-reflective dots on the mask face (receptacle-local: x normal, y = u, z = -v).
    face_x = -C.TARGET_FACE_SETBACK_IN * C.INCH
    r_dot = C.TARGET_DOT_DIAMETER_IN * C.INCH / 2
    relief = DOT_RELIEF_IN * C.INCH
    for k, (u, v) in enumerate(C.TARGET_DOTS_IN):
        y = C.TARGET_CENTRE_OFFSET + u * C.INCH
        z = -v * C.INCH
        geoms.append(ET.Element("geom", {
            "name": f"dot{k}", "type": "cylinder", "material": "tgt_dot",
            "fromto": _fmt([face_x, y, z, face_x - relief, y, z]), "size": f"{r_dot:.9g}"}))
    for g in geoms:
        g.set("name", f"{prefix}_{g.get('name')}")
        g.set("class", "rec")
        # Re-express positions from receptacle-local to the body frame.
        if "fromto" in g.attrib:
            ft = np.array([float(x) for x in g.get("fromto").split()]).reshape(2, 3)
            ft = ft @ rot_in_body.T + origin_in_body
            g.set("fromto", _fmt(ft.reshape(-1)))
        else:
            pos = np.array([float(x) for x in g.get("pos", "0 0 0").split()])
            g.set("pos", _fmt(rot_in_body @ pos + origin_in_body))
            g.set("quat", _fmt(mat_to_quat(rot_in_body)))
        out.append(g)
    return out


def _node_body(truss, node: int, name: str, centre_local: np.ndarray, body_origin_local: np.ndarray,
               body_rot_local: np.ndarray, to_local_rot: np.ndarray) -> list[ET.Element]:
    """Geoms of a node hub and all its receptacles, in a body's frame."""
    hub = copy.deepcopy(_load("node.xml").find("worldbody/body/geom"))
    hub.set("name", f"{name}_hub")
    hub.set("class", "node")
    hub.set("pos", _fmt(body_rot_local.T @ (centre_local - body_origin_local)))
    geoms = [hub]
    for s in truss.struts_at(node):
        geoms += _receptacle_geoms(truss, s, node, f"{name}_rec{s}", to_local_rot, centre_local,
                                   body_origin_local, body_rot_local)
    return geoms


def _strut_geom(name: str, p0: np.ndarray, p1: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> ET.Element:
    """Capsule of an installed strut between its receptacles' joint faces."""
    g = copy.deepcopy(_load("strut.xml").find("worldbody/geom"))
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    a = p0 + C.RECEPTACLE_JOINT_OFFSET * d
    b = p1 - C.RECEPTACLE_JOINT_OFFSET * d
    g.set("name", name)
    g.set("fromto", _fmt(np.concatenate([rot.T @ (a - origin), rot.T @ (b - origin)])))
    return g


@dataclasses.dataclass(frozen=True)
class _InstallFrame:
    """The install frame of a scene: base-frame points to it, deflected node centres."""

    truss: object
    origin: np.ndarray
    rot: np.ndarray
    deflection: object
    gravity_scale: float

    def local(self, p) -> np.ndarray:
        """Base-frame point to the install frame."""
        return self.rot.T @ (np.asarray(p) - self.origin)

    def node_now(self, n: int) -> np.ndarray:
        """Deflected node centre, base frame."""
        return self.truss.node_pos[n] + self.gravity_scale * self.deflection.nodes_gravity[n, :3]


def build_install_scene(plan: AssemblyPlan, number: int, *, gravity_scale: float = 1.0,
                        lens: str = C.DEFAULT_LENS, finger_joints: bool = True,
                        obstacle_pairs: bool = True, wrist_pose: np.ndarray | None = None,
                        light_intensity: float = 1.0) -> InstallScene:
    """Build the local MuJoCo scene of one install.

    Args:
        plan: The resolved assembly plan.
        number: Install number (1-based).
        gravity_scale: 0 for orbit, 1 for the laboratory; scales the sag of all
            nodes and the scene's gravity.
        lens: ``"12mm"`` (paper's choice) or ``"6mm"``.
        finger_joints: Keep the four finger slide joints and their actuators
            (the native plant); False makes the fingers part of the end-effector
            body (fewer DOF for MJX).
        obstacle_pairs: Add contact pairs between the end-effector's collision
            proxies and the pre-installed struts.
        wrist_pose: Initial tool pose in the install frame (4x4); the VAP when None.
        light_intensity: Relative intensity of the housing lights (1.0 suits 12 in).

    Returns:
        The :class:`InstallScene`.

    Raises:
        KeyError: For an unknown install number.
        ValueError: For a bad lens, gravity scale or light intensity.
    """
    ins = plan[number]
    truss = plan.truss
    if not (math.isfinite(gravity_scale) and gravity_scale >= 0):
        raise ValueError(f"gravity_scale must be >= 0, got {gravity_scale!r}")
    if not (math.isfinite(light_intensity) and light_intensity >= 0):
        raise ValueError(f"light_intensity must be >= 0, got {light_intensity!r}")
    fovy = C.fovy_deg(lens)
    origin, rot, left, _ = truss.insertion_frame(ins.strut)
    gs = float(gravity_scale)
    frame = _InstallFrame(truss=truss, origin=origin, rot=rot, deflection=ins.deflection, gravity_scale=gs)

    root = _scene_root(number, ins.name, rot, gs)
    ee_root = _load("end_effector.xml")
    _merge_part_defaults(root, ee_root)
    world = ET.SubElement(root, "worldbody")
    movable, sides = _add_receptacle_nodes(world, plan, ins, frame, left)
    obstacles = _add_obstacles(world, truss, ins, movable, frame)
    if wrist_pose is None:
        pose = truss.local_pose(ins.strut, truss.vap_pose(ins.strut))
    else:
        pose = np.asarray(wrist_pose, dtype=float)
    _add_end_effector(world, ee_root, truss, ins, pose, fovy, light_intensity, finger_joints, left, rot)
    _add_contacts(root, truss, ins.strut, sides, obstacles if obstacle_pairs else [])
    _add_sensors_actuators_keyframe(root, finger_joints, movable, pose)
    ET.indent(root)
    xml = ET.tostring(root, encoding="unicode")
    if movable is not None:
        xml = _settle_springref(xml, movable)
    return InstallScene(xml=xml, install=ins, frame_origin=np.asarray(origin), frame_rot=np.asarray(rot),
                        gravity_scale=gs, lens=lens, movable=movable, receptacle_sides=sides,
                        obstacles=obstacles, wrist_pose=pose)


def _scene_root(number: int, name: str, rot: np.ndarray, gs: float) -> ET.Element:
    """The ``<mujoco>`` element with compiler, physics options (gravity in the install
    frame) and the visual settings of the camera pictures."""
    root = ET.Element("mujoco", {"model": f"asal_install_{number}_{name}"})
    ET.SubElement(root, "compiler", {"angle": "degree", "autolimits": "true"})
    g_local = rot.T @ np.array([0.0, 0.0, -C.G0 * gs])
    ET.SubElement(root, "option", {
        "timestep": f"{TIMESTEP}", "gravity": _fmt(g_local), "integrator": "implicitfast",
        "iterations": str(SOLVER_ITERATIONS), "ls_iterations": str(LINE_SEARCH_ITERATIONS), "cone": "pyramidal"})
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "headlight", {"ambient": _fmt([C.ROOM_LIGHT_AMBIENT] * 3),
                                        "diffuse": _fmt([C.ROOM_LIGHT_DIFFUSE] * 3), "specular": "0 0 0"})
    ET.SubElement(visual, "quality", {"shadowsize": str(SHADOW_MAP_SIZE)})
    ET.SubElement(visual, "global", {"offwidth": str(C.IMAGE_WIDTH_PX), "offheight": str(C.IMAGE_HEIGHT_PX)})
    return root


def _merge_part_defaults(root: ET.Element, ee_root: ET.Element) -> None:
    """Copy the parts' default classes and materials (each material once) into the scene."""
    default = ET.SubElement(root, "default")
    asset = ET.SubElement(root, "asset")
    seen_mat = set()
    for part in (ee_root, _load("receptacle.xml"), _load("node.xml"), _load("strut.xml")):
        for d in part.findall("default/default"):
            default.append(copy.deepcopy(d))
        for m in part.findall("asset/material"):
            if m.get("name") not in seen_mat:
                seen_mat.add(m.get("name"))
                asset.append(copy.deepcopy(m))


def _groove_site(body: ET.Element, side: str, pos: np.ndarray) -> None:
    ET.SubElement(body, "site", {"name": f"groove_{side}", "pos": _fmt(pos), "size": f"{GROOVE_SITE_SIZE}",
                                 "group": "3"})


def _add_receptacle_nodes(world: ET.Element, plan: AssemblyPlan, ins: Install, frame: _InstallFrame,
                          left: int) -> tuple[MovableInfo | None, dict[str, int]]:
    """The install's receptacle nodes at their deflected positions, a compliant one as
    the movable receptacle.

    Returns:
        ``(movable, sides)``: the movable-receptacle model (or None) and which end
        (``"l"``/``"r"``) captures which node.
    """
    truss = plan.truss
    movable = None
    rec_nodes = list(ins.receptacle_nodes)
    sides = {("l" if n == left else "r"): n for n in rec_nodes}
    eye = np.eye(3)
    for k, n in enumerate(rec_nodes):
        name = f"node_{truss.node_names[n]}"
        side = "l" if n == left else "r"
        if ins.movable_node == n and frame.gravity_scale > 0:
            movable = _movable_model(plan, ins, k, frame.gravity_scale, frame.local, frame.node_now)
            _add_movable_body(world, truss, ins, n, name, side, movable, frame)
        else:
            centre = frame.local(frame.node_now(n))
            body = ET.SubElement(world, "body", {"name": name, "pos": _fmt(centre)})
            for g in _node_body(truss, n, name, centre, centre, eye, frame.rot):
                body.append(g)
            rec = truss.receptacle(ins.strut, n)
            _groove_site(body, side, frame.local(rec.groove_centre + frame.gravity_scale * ins.deflection.gravity[k])
                         - centre)
    return movable, sides


def _add_movable_body(world: ET.Element, truss, ins: Install, n: int, name: str, side: str,
                      movable: MovableInfo, frame: _InstallFrame) -> None:
    """The movable receptacle: a body on two hinges and a stiff slide at the pivot."""
    local = frame.local
    pivot_body = ET.SubElement(world, "body", {"name": "movable_pivot", "pos": _fmt(movable.pivot)})
    mass = _node_mass(truss, n)
    ET.SubElement(pivot_body, "inertial", {"pos": _fmt(local(truss.node_pos[n]) - movable.pivot),
                                          "mass": f"{mass:.6g}",
                                          "diaginertia": _fmt([PIVOT_BODY_INERTIA] * 3)})
    inertia = mass * float(np.sum((local(truss.node_pos[n]) - movable.pivot) ** 2))
    for j in range(3):
        # Two hinges sweep the arc about the attached end (paper §5.2, fig. 19); a stiff
        # slide along the arm carries the frame model's small radial compliance.
        hinge = j < 2
        damping = 2 * PIVOT_DAMPING_RATIO * math.sqrt(movable.stiffness[j] * (inertia if hinge else mass))
        ref = math.degrees(movable.springref[j]) if hinge else movable.springref[j]
        ET.SubElement(pivot_body, "joint", {
            "name": f"movable_{'hinge' if hinge else 'slide'}{j if hinge else ''}",
            "type": "hinge" if hinge else "slide", "axis": _fmt(movable.axes[j]),
            "stiffness": f"{movable.stiffness[j]:.9g}", "springref": f"{ref:.9g}",
            "damping": f"{damping:.6g}"})
    # The body frame sits at the pivot; geoms at the node's nominal (undeflected)
    # position, so q = 0 is the undeflected truss and q_static its sag.
    for g in _node_body(truss, n, name, local(truss.node_pos[n]), movable.pivot, np.eye(3), frame.rot):
        pivot_body.append(g)
    arm = _strut_geom("movable_arm", truss.node_pos[movable.pivot_node], truss.node_pos[n], frame.origin, frame.rot)
    arm.set("fromto", _fmt(np.array([float(x) for x in arm.get("fromto").split()]) - np.tile(movable.pivot, 2)))
    pivot_body.append(arm)
    _groove_site(pivot_body, side, local(truss.receptacle(ins.strut, n).groove_centre) - movable.pivot)


def _add_obstacles(world: ET.Element, truss, ins: Install, movable: MovableInfo | None,
                   frame: _InstallFrame) -> list[str]:
    """The pre-installed struts at the install's nodes, as capsules; returns their geom names."""
    obstacles = []
    arm = None
    if movable is not None:
        arm = truss.strut_id(f"{truss.node_names[movable.node]}-{truss.node_names[movable.pivot_node]}")
    for s in ins.preinstalled:
        st = truss.struts[s]
        if s == arm:
            continue  # the movable receptacle's own arm moves with it
        gname = f"obstacle_{st.name}"
        world.append(_strut_geom(gname, frame.node_now(st.node_a), frame.node_now(st.node_b), frame.origin,
                                 frame.rot))
        obstacles.append(gname)
    return obstacles


def _add_end_effector(world: ET.Element, ee_root: ET.Element, truss, ins: Install, pose: np.ndarray, fovy: float,
                      light_intensity: float, finger_joints: bool, left: int, rot: np.ndarray) -> None:
    """The end-effector on the mocap wrist at ``pose``: compliant roll, cameras, housing
    lights, the single install's carried node, and rigid fingers unless ``finger_joints``."""
    wrist = ET.SubElement(world, "body", {"name": "wrist", "mocap": "true", "pos": _fmt(pose[:3, 3]),
                                          "quat": _fmt(mat_to_quat(pose[:3, :3]))})
    ee = copy.deepcopy(ee_root.find("worldbody/body"))
    wrist.append(ee)
    roll = ee.find("joint[@name='ee_roll']")
    roll.set("stiffness", f"{EE_ROLL_STIFFNESS:.9g}")
    roll.set("damping", f"{EE_ROLL_DAMPING:.9g}")
    for cam in ee.findall("camera"):
        cam.set("fovy", f"{fovy:.9g}")
    _add_housing_lights(ee, light_intensity)
    if ins.new_node is not None:
        # Single install: the strut arrives with its free-end node pre-attached (paper §2);
        # it rides on the end-effector at the end opposite the captured receptacle.
        side = -1.0 if list(ins.receptacle_nodes)[0] == left else 1.0
        centre = np.array([0.0, side * (C.END_EFFECTOR_LENGTH / 2 + C.RECEPTACLE_GROOVE_OFFSET), 0.0])
        carried = ET.SubElement(ee, "body", {"name": "carried_node", "pos": _fmt(centre)})
        for g in _node_body(truss, ins.new_node, f"node_{truss.node_names[ins.new_node]}", centre, centre,
                            np.eye(3), rot):
            carried.append(g)
    if not finger_joints:
        _make_fingers_rigid(ee)


def _add_housing_lights(ee: ET.Element, light_intensity: float) -> None:
    """A ring of spot lights around each camera, aimed along the tool X (paper §3)."""
    for side in ("l", "r"):
        site = ee.find(f"site[@name='cam_{side}']")
        cp = np.array([float(x) for x in site.get("pos").split()])
        for k in range(C.LIGHTS_PER_HOUSING):
            a = 2 * math.pi * k / C.LIGHTS_PER_HOUSING
            off = C.LIGHT_RING_RADIUS_IN * C.INCH * np.array([0.0, math.cos(a), math.sin(a)])
            dif = C.LIGHT_DIFFUSE_AT_UNIT_INTENSITY * light_intensity
            ET.SubElement(ee, "light", {
                "name": f"light_{side}{k}", "pos": _fmt(cp + off), "dir": "1 0 0", "mode": "fixed",
                "diffuse": _fmt([dif] * 3), "specular": _fmt([LIGHT_SPECULAR_FRACTION * dif] * 3),
                "ambient": "0 0 0", "cutoff": f"{C.LIGHT_CUTOFF_DEG}", "exponent": f"{C.LIGHT_EXPONENT}",
                "castshadow": "true", "attenuation": _fmt(C.LIGHT_ATTENUATION)})


def _make_fingers_rigid(ee: ET.Element) -> None:
    """Move the finger bodies' geoms into the end-effector body (no finger joints)."""
    for body in list(ee.findall("body")):
        if body.get("name", "").startswith("finger_"):
            pos = np.array([float(x) for x in body.get("pos").split()])
            for g in body.findall("geom"):
                gp = np.array([float(x) for x in g.get("pos").split()])
                g.set("pos", _fmt(gp + pos))
                g.set("class", "finger")
                ee.append(g)
            ee.remove(body)


def _add_contacts(root: ET.Element, truss, strut: int, sides: dict[str, int], obstacles: list[str]) -> None:
    """Explicit contact pairs only: finger jaws and chamfers against their own
    receptacle's groove, and the end-effector's collision proxies against ``obstacles``."""
    contact = ET.SubElement(root, "contact")
    for side, n in sides.items():
        groove = f"node_{truss.node_names[n]}_rec{strut}_groove_proxy"
        for part in ("jaw", "chamfer"):
            for f in ("upper", "lower"):
                ET.SubElement(contact, "pair", {"geom1": f"{part}_{side}_{f}", "geom2": groove,
                                                "condim": "3", "friction": _fmt(FINGER_FRICTION)})
    for ob in obstacles:
        for proxy in ("ee_beam", "housing_l", "housing_r", "carried_strut"):
            ET.SubElement(contact, "pair", {"geom1": proxy, "geom2": ob, "condim": "1"})


def _add_sensors_actuators_keyframe(root: ET.Element, finger_joints: bool, movable: MovableInfo | None,
                                    pose: np.ndarray) -> None:
    """The wrist force-torque sensor, the finger actuators and the ``vap`` keyframe."""
    sensor = ET.SubElement(root, "sensor")
    ET.SubElement(sensor, "force", {"name": "wrist_force", "site": "wrist_ft"})
    ET.SubElement(sensor, "torque", {"name": "wrist_torque", "site": "wrist_ft"})
    if finger_joints:
        act = ET.SubElement(root, "actuator")
        for side in ("l", "r"):
            for f in ("upper", "lower"):
                lo, hi = (-C.FINGER_STROKE_IN * C.INCH, 0.0) if f == "upper" else (0.0, C.FINGER_STROKE_IN * C.INCH)
                ET.SubElement(act, "position", {"name": f"finger_{side}_{f}", "joint": f"finger_{side}_{f}",
                                                "kp": f"{FINGER_KP:.9g}", "ctrlrange": _fmt([lo, hi])})
    qpos = [0.0]  # ee_roll
    if finger_joints:
        qpos += [0.0] * 4
    if movable is not None:
        # MuJoCo orders joints by body tree: the pivot body comes before the wrist.
        qpos = list(movable.q_static) + qpos
    keyframe = ET.SubElement(root, "keyframe")
    ET.SubElement(keyframe, "key", {"name": "vap", "qpos": _fmt(qpos), "mpos": _fmt(pose[:3, 3]),
                                    "mquat": _fmt(mat_to_quat(pose[:3, :3]))})


def _settle_springref(xml: str, movable: MovableInfo) -> str:
    """Set the pivot springs' rest angles so that gravity at ``q_static`` is balanced.

    The first estimate in :func:`_movable_model` takes the gravity torque at the
    undeflected pose; here it is taken from MuJoCo at the sagged pose itself
    (``qfrc_bias`` at rest is minus the generalized gravity force), so the static
    equilibrium of the compiled model is the frame model's sag.
    """
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    names = ["movable_hinge0", "movable_hinge1", "movable_slide"]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in names]
    qadr = [model.jnt_qposadr[i] for i in ids]
    dadr = [model.jnt_dofadr[i] for i in ids]
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"groove_{movable.side}")
    mujoco.mj_kinematics(model, data)
    target = data.site_xpos[site] + movable.sag
    # Newton on the exact kinematics: the small-angle projection misses the arc's
    # radial drop (R theta^2 / 2, about 1 % of the sag at install 5).
    q = movable.q_static.copy()
    jac = np.zeros((3, model.nv))
    for _ in range(8):
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = target - data.site_xpos[site]
        if np.linalg.norm(err) < 1e-12:
            break
        mujoco.mj_jacSite(model, data, jac, None, site)
        q = q + np.linalg.solve(jac[:, dadr], err)
    movable.q_static = q
    data.qpos[qadr] = q
    mujoco.mj_forward(model, data)
    tau = -data.qfrc_bias[dadr]
    movable.springref = movable.q_static - tau / movable.stiffness
    root = ET.fromstring(xml)
    for j, nm in enumerate(names):
        ref = math.degrees(movable.springref[j]) if j < 2 else movable.springref[j]
        root.find(f".//joint[@name='{nm}']").set("springref", f"{ref:.12g}")
    key = root.find("keyframe/key")
    qpos = np.array([float(x) for x in key.get("qpos").split()])
    qpos[:3] = q  # the pivot body precedes the wrist in the tree
    key.set("qpos", _fmt(qpos))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _node_mass(truss, node: int) -> float:
    return C.NODE_MASS + C.RECEPTACLE_MASS * len(truss.struts_at(node))


def _movable_model(plan: AssemblyPlan, ins: Install, k: int, gs: float, local, node_now) -> MovableInfo:
    """Pivot, hinge axes and springs of the movable receptacle (see module doc)."""
    truss = plan.truss
    n = ins.receptacle_nodes[k]
    defl = ins.deflection
    pc = pivot_compliance(truss, ins, k, gravity_scale=gs)
    if pc is None:
        raise ValueError(f"install {ins.number}: movable node {truss.node_names[n]} has no installed strut")
    pivot_node = pc.node
    pivot = local(pc.pivot)
    R_lb = np.stack([local(np.eye(3)[i]) - local(np.zeros(3)) for i in range(3)], axis=1)  # base->local
    axes = pc.axes @ R_lb.T
    rhat = axes[2]
    R = float(np.linalg.norm(local(truss.receptacle(ins.strut, n).groove_centre) - pivot))
    sag = gs * (R_lb @ defl.gravity[k])
    stiffness = np.where(np.isfinite(pc.stiffness), pc.stiffness, PIVOT_RIGID_STIFFNESS)
    q_static = np.zeros(3)
    for j, e in enumerate(axes):
        # Hinges: tangent direction of the arc and arm length; slide: along the arm.
        direction, scale = (np.cross(e, rhat), R) if j < 2 else (rhat, 1.0)
        q_static[j] = float(sag @ direction) / scale
    # Rest positions are set against MuJoCo's own gravity at the sagged pose.
    springref = q_static.copy()
    side = "l" if n == truss.insertion_frame(ins.strut)[2] else "r"
    return MovableInfo(node=n, pivot_node=pivot_node, pivot=pivot, axes=axes, stiffness=stiffness,
                       springref=springref, q_static=q_static, sag=sag, side=side)


def measure_capture_zone(model, data, side: str = "l") -> dict[str, float]:
    """Capture-zone dimensions of one finger pair, measured on a compiled scene [in].

    Reads the finger jaw, chamfer and palm geoms and the captured receptacle's
    groove from the model at its current state, in the end-effector (tool) frame,
    so it checks the hardware as built, not the constants it was built from.

    Args:
        model: Compiled ``mujoco.MjModel`` of an install scene.
        data: Its ``mujoco.MjData`` after ``mj_forward`` (fingers open).
        side: ``"l"`` or ``"r"`` finger pair.

    Returns:
        Dict with ``tip_clearance``, ``jaw_length``, ``palm_gap`` (palm face to
        jaw back, 0 when flush), ``chamfer_x``, ``chamfer_z``, ``chamfer_gap``
        (chamfer start to the jaw's inner tip corner), ``groove_diameter``,
        ``groove_width``, and the derived margins ``margin_x_contact``,
        ``margin_x``, ``margin_y``, ``margin_z_contact``, ``margin_z``.
    """
    def gid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"geom {name!r} not in the model")
        return i

    ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ee")
    r_ee = data.xmat[ee].reshape(3, 3)
    p_ee = data.xpos[ee]

    def in_ee(i):
        return r_ee.T @ (data.geom_xpos[i] - p_ee), r_ee.T @ data.geom_xmat[i].reshape(3, 3)

    up, up_rot = in_ee(gid(f"jaw_{side}_upper"))
    lo, _ = in_ee(gid(f"jaw_{side}_lower"))
    up_size = model.geom_size[gid(f"jaw_{side}_upper")]
    lo_size = model.geom_size[gid(f"jaw_{side}_lower")]
    palm, _ = in_ee(gid(f"palm_{side}"))
    palm_size = model.geom_size[gid(f"palm_{side}")]
    ch, ch_rot = in_ee(gid(f"chamfer_{side}_upper"))
    ch_size = model.geom_size[gid(f"chamfer_{side}_upper")]
    groove = [i for i in range(model.ngeom)
              if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").endswith("_groove")
              and model.geom_type[i] == mujoco.mjtGeom.mjGEOM_CYLINDER]
    # The captured receptacle's groove: the one nearest this finger pair.
    gpos = [np.linalg.norm(in_ee(i)[0] - up * np.array([1, 1, 0])) for i in groove]
    g = groove[int(np.argmin(gpos))]
    inch = C.INCH
    along = ch_rot[:, 0] * 2 * ch_size[0]  # the chamfer plate's extent along its length
    # Where the chamfer's inner face starts, against the jaw's inner tip corner.
    start = ch - along / 2 - ch_rot[:, 2] * ch_size[2]
    tip = np.array([up[0] + up_size[0], up[1], up[2] - up_size[2]])
    out = {
        "tip_clearance": ((up[2] - up_size[2]) - (lo[2] + lo_size[2])) / inch,
        "jaw_length": 2 * up_size[0] / inch,
        "palm_gap": ((up[0] - up_size[0]) - (palm[0] + palm_size[0])) / inch,
        "chamfer_x": abs(along[0]) / inch,
        "chamfer_z": abs(along[2]) / inch,
        "chamfer_gap": float(np.linalg.norm(start - tip)) / inch,
        "groove_diameter": 2 * model.geom_size[g][0] / inch,
        "groove_width": 2 * model.geom_size[g][1] / inch,
    }
    out["margin_x_contact"] = (out["jaw_length"] - out["groove_diameter"]) / 2
    out["margin_x"] = out["margin_x_contact"] + out["chamfer_x"]
    out["margin_z_contact"] = (out["tip_clearance"] - out["groove_diameter"]) / 2
    out["margin_z"] = out["margin_z_contact"] + out["chamfer_z"]
    out["margin_y"] = out["groove_width"] / 2
    return out
