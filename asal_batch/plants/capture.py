"""Receptacle capture decided by contact physics (paper §3, fig. 9).

One finger pair and one receptacle, local to the tool frame (paper §3: X the
range toward the structure, Y along the end-effector and the receptacle axis, Z
the finger closing direction). The physics, not a box of margins, decides whether
a receptacle offset from the nominal grasp is captured:

* **Fingers**: two jaws on slide joints along Z, driven closed by force-limited
  position actuators. Each jaw is a blade of ``jaw_length_in`` along X whose
  closing edge is bevelled at 45 deg on both Y sides (a box turned 45 deg about
  X, so its cross-section is a diamond ``thickness_in`` wide): the bevels find
  the vee groove. Open, the closing edges are ``tip_clearance_in`` apart, and a
  45 deg lead-in chamfer of ``chamfer_in`` legs sits ahead of each jaw's tip.
* **Receptacle**: the groove base as a capsule along Y (``groove_diameter_in``)
  between two shoulder boxes of the larger body (``outer_diameter_in``)
  ``groove_width_in`` apart; a jaw that lands on a shoulder stops there.
* **Mount**: the receptacle hangs on translational springs along tool X, Y, Z
  (``stiffness``, the node's compliance in the frame model), from a mount that
  the robot's approach moves kinematically (a stiff servo on a heavy body).
* **Sequence**: the approach along +X from ``APPROACH_IN`` short of the grasp
  (so the tips meet a receptacle that is too high or too low, paper §3 "before
  contact is made"), then the close, then a short settle.

Only explicit ``<pair>`` contacts exist, between primitives MJX collides (box-
capsule, box-box; MJX 4.1 has no box-cylinder). The capture zone that comes out
is a consequence of geometry, friction, stiffness and finger force: the jaw
corners and the chamfer tips slide on the round groove base as long as the
contact normal is steeper than the friction angle; ``asal-batch capture-zone``
measures the zone (``constants.CAPTURE_*`` say what sets each half-width).

Two backends give the same answer: the C engine through ``mujoco.rollout``
(threads on host) and MJX (one ``jax.jit``, vmapped over the offsets).
"""

from __future__ import annotations

import dataclasses
import functools
import threading

import mujoco
import numpy as np

from asal_batch import constants as C
from asal_batch import host_device_count

IN = C.INCH

#: Physics step [s]. choice: 2 ms resolves the 4 ms contact time constant
#: (``CONTACT_SOLREF``), MuJoCo's stable minimum being two steps.
TIMESTEP = 0.002
#: Contact solref (time constant [s], damping ratio). choice: stiff enough that a
#: 100 N squeeze sinks a jaw well under 0.01 in into the groove.
CONTACT_SOLREF = (0.004, 1.0)
#: Contact impedance (dmin, dmax, width [m]). choice: MuJoCo's default; both are
#: set on the pairs (explicit pairs do not take the geoms' solref).
CONTACT_SOLIMP = (0.9, 0.95, 0.001)
#: Friction cone and impedance ratio. choice: an elliptic cone with impratio 10
#: makes friction nearly as stiff as the normal contact, so a finger tip that
#: friction holds stays put instead of creeping (MuJoCo's soft-contact slip).
CONE, IMPRATIO = "elliptic", 10.0
#: Steps of the approach, the close and the settle. choice: the approach moves
#: ``APPROACH_IN`` in 0.4 s with a cosine ramp, slow against the receptacle's
#: 14 Hz mount so that the tips push it quasi-statically; the close ramps the
#: finger targets over 0.3 s; 0.1 s lets the mount come to rest.
APPROACH_STEPS, CLOSE_STEPS, SETTLE_STEPS = 200, 150, 50
NSTEP = APPROACH_STEPS + CLOSE_STEPS + SETTLE_STEPS
#: Distance the fingers start short of the grasp along X [in]. choice: the open
#: jaws' chamfer tips clear a receptacle up to 1 in behind the grasp.
APPROACH_IN = 2.5
#: Finger position-servo gain [N/m] and moving mass [kg]. choice: 200 rad/s, 0.4
#: rad per step; the target lies at the jaw centreline, so a seated or blocked
#: finger presses with the force limit.
FINGER_KP, FINGER_MASS = 2.0e4, 0.5
#: Mount servo: mass [kg] and natural frequency [rad/s]. choice: the robot is
#: position controlled; a 1000 kg mount at 100 rad/s moves 0.03 mm under 300 N.
MOUNT_MASS, MOUNT_OMEGA = 1000.0, 100.0
#: Blade height of each jaw above its closing edge and thickness of the chamfer
#: plate [in]. choice: only the closing edge, the corners and the lead-in touch.
CHAMFER_PLATE_IN = 0.02
#: Length of each shoulder box along Y [in]. choice: longer than a blade is thick.
SHOULDER_LENGTH_IN = 0.5
#: Half-length of each shoulder box along X [in]. choice: the shoulder's circle of
#: 1.25 in is as high as the box over the seat (|x| < 0.44 in, 45 deg of arc) and
#: the box stays clear of the prongs (|x| > 0.625 in).
SHOULDER_HALF_X_IN = 0.44
#: Capture tolerances [in] on the state after the close (see ``captured_from``):
#: groove centre inside the seat's play widened by this (choice: contact
#: softness sinks a squeezed groove under 0.01 in), and the seats within this of
#: the groove diameter (choice: far below the 0.25 in a shoulder landing leaves).
SEAT_TOL_IN = 0.05
GAP_TOL_IN = 0.05


@dataclasses.dataclass(frozen=True)
class CaptureGeometry:
    """Geometry, contact and drive of one finger pair and its receptacle.

    Lengths in inches (the paper's units); ``stiffness`` [N/m], ``finger_force``
    [N]. Defaults are the paper's §3 hardware and the choices in ``constants``.
    """

    tip_clearance_in: float = C.FINGER_TIP_CLEARANCE_IN
    groove_diameter_in: float = C.RECEPTACLE_GROOVE_DIAMETER_IN
    outer_diameter_in: float = C.RECEPTACLE_OUTER_DIAMETER_IN
    groove_width_in: float = C.VEE_GROOVE_WIDTH_IN
    jaw_length_in: float = C.FINGER_JAW_LENGTH_IN
    thickness_in: float = C.FINGER_THICKNESS_IN
    chamfer_in: float = C.CAPTURE_CHAMFER_LEG_IN
    finger_friction: float = C.CAPTURE_FINGER_FRICTION
    stiffness: float = C.CAPTURE_MOUNT_STIFFNESS
    finger_force: float = C.CAPTURE_FINGER_FORCE
    receptacle_mass: float = C.PIVOT_NODE_MASS


@dataclasses.dataclass(frozen=True)
class CaptureResult:
    """The state after each close (arrays over the batch of offsets)."""

    #: (B,) True where the receptacle is seated in the vee between closed jaws.
    captured: np.ndarray
    #: (B, 3) receptacle displacement from its rest on the mount, tool frame [m].
    displacement: np.ndarray
    #: (B, 3) force the receptacle puts on its mount (the structure), tool frame [N].
    mount_force: np.ndarray
    #: (B,) distance between the closing edges after the close [m].
    finger_gap: np.ndarray
    #: (B, 3) groove centre relative to the jaw centreline after the close [m].
    groove_offset: np.ndarray


#: Depth of each prong's straight inner wall below the seat [in]. choice: past the
#: groove centre when the seat clamps the groove, so a seated receptacle cannot
#: slip out under a wall along X.
PRONG_WALL_IN = 0.4
#: Radius of the rounded edge of each prong tip [in]. choice: a 0.03 in (0.8 mm)
#: edge break, deeper than the contact penetration, so the edge box stays clear.
TIP_RADIUS_IN = 0.03


def _finger_xml(name: str, sign: float, g: CaptureGeometry) -> str:
    """One finger (upper: sign +1, closing toward -Z) in the XZ profile of fig. 9.

    A seat of ``jaw_length_in`` along X (the blade whose 45 deg Y bevels find the
    vee) between two prongs; each prong is a straight inner wall ending in a tip
    chamfered at 45 deg on both sides with ``chamfer_in`` legs (a box turned 45 deg
    about Y), so the tips are ``tip_clearance_in`` apart when open: the inner
    chamfers push an X-offset receptacle into the seat as the finger closes, the
    front prong's outer chamfer pushes a Z-offset one toward the centre on approach.
    """
    half_len = g.jaw_length_in * IN / 2
    c, pw = g.chamfer_in * IN, PRONG_WALL_IN * IN
    tip = g.tip_clearance_in * IN / 2
    seat = tip + TIP_RADIUS_IN * IN + c + pw  # open seat height above the centreline
    s = g.thickness_in * IN / (2 * np.sqrt(2))  # diamond half side: width = thickness
    t2 = g.thickness_in * IN / 2
    rho = TIP_RADIUS_IN * IN
    geoms = (f'<geom name="seat_{name}" type="box" size="{half_len} {s} {s}" '
             f'pos="0 0 {sign * (seat + s * np.sqrt(2))}" euler="45 0 0"/>')
    for side, sx in (("f", 1.0), ("b", -1.0)):
        x_tip = sx * (half_len + c)
        # The tip edge runs along Y, parallel to the groove base: a box edge there
        # gets face normals from MJX's capsule-box collider (not the C engine's
        # radial one), so the edge is rounded by a capsule that both collide alike.
        geoms += (f'<geom name="wall_{side}_{name}" type="box" size="{c} {t2} {pw / 2}" '
                  f'pos="{x_tip} 0 {sign * (seat - pw / 2)}"/>'
                  f'<geom name="tip_{side}_{name}" type="box" size="{c / np.sqrt(2)} {t2} {c / np.sqrt(2)}" '
                  f'pos="{x_tip} 0 {sign * (tip + rho + c)}" euler="0 45 0"/>'
                  f'<geom name="nose_{side}_{name}" type="capsule" size="{rho}" '
                  f'fromto="{x_tip} {-t2} {sign * (tip + rho)} {x_tip} {t2} {sign * (tip + rho)}"/>')
    lo, hi = (-seat, 0) if sign > 0 else (0, seat)
    return f"""
  <body name="finger_{name}">
   <joint name="finger_{name}" type="slide" axis="0 0 1" range="{lo} {hi}" limited="true"/>
   <inertial pos="0 0 {sign * seat}" mass="{FINGER_MASS}" diaginertia="1e-4 1e-4 1e-4"/>
   {geoms}
  </body>"""


def _seat_open(g: CaptureGeometry) -> float:
    """Open seat height above the centreline [m]."""
    return (g.tip_clearance_in / 2 + TIP_RADIUS_IN + g.chamfer_in + PRONG_WALL_IN) * IN


def capture_xml(g: CaptureGeometry = CaptureGeometry()) -> str:
    """MJCF of the capture model for geometry ``g`` (metres, tool frame)."""
    r, ro, w = g.groove_diameter_in * IN / 2, g.outer_diameter_in * IN / 2, g.groove_width_in * IN
    sl, sx = SHOULDER_LENGTH_IN * IN, SHOULDER_HALF_X_IN * IN
    m = g.receptacle_mass
    damp = 2 * np.sqrt(g.stiffness * m)  # critical: the mount settles without ringing
    kp_m = MOUNT_MASS * MOUNT_OMEGA**2
    kv_m = 2 * MOUNT_MASS * MOUNT_OMEGA
    kv_f = 2 * np.sqrt(FINGER_KP * FINGER_MASS)
    mu = g.finger_friction
    pairs = ""
    fingers = ("up", "lo")
    fr = f'friction="{mu} {mu} 0.005 0.0001 0.0001"'
    for f in fingers:
        for t in ("groove", "shoulder_a", "shoulder_b"):
            pairs += f'  <pair geom1="seat_{f}" geom2="{t}" {fr}/>\n'
        # The prongs stand outside the shoulders along X (``SHOULDER_HALF_X_IN``):
        # they meet only the groove base.
        for p in ("wall_f", "tip_f", "nose_f", "wall_b", "tip_b", "nose_b"):
            pairs += f'  <pair geom1="{p}_{f}" geom2="groove" {fr}/>\n'
    mount_joints = "".join(
        f'<joint name="mount_{a}" type="slide" axis="{v}"/>' for a, v in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")))
    rec_joints = "".join(
        f'<joint name="rec_{a}" type="slide" axis="{v}" stiffness="{g.stiffness}" damping="{damp}"/>'
        for a, v in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")))
    acts = "".join(f'<position joint="mount_{a}" kp="{kp_m}" kv="{kv_m}"/>' for a in "xyz")
    acts += "".join(f'<position joint="finger_{f}" kp="{FINGER_KP}" kv="{kv_f}" forcelimited="true" '
                    f'forcerange="{-g.finger_force} {g.finger_force}"/>' for f in fingers)
    return f"""<mujoco model="asal_capture">
 <option timestep="{TIMESTEP}" gravity="0 0 0" integrator="implicitfast" cone="{CONE}" impratio="{IMPRATIO}"/>
 <default><geom contype="0" conaffinity="0"/>
  <pair solref="{CONTACT_SOLREF[0]} {CONTACT_SOLREF[1]}" solimp="{CONTACT_SOLIMP[0]} {CONTACT_SOLIMP[1]} {CONTACT_SOLIMP[2]}"/></default>
 <worldbody>{_finger_xml("up", 1.0, g)}{_finger_xml("lo", -1.0, g)}
  <body name="mount">
   {mount_joints}
   <inertial pos="0 0 0" mass="{MOUNT_MASS}" diaginertia="1 1 1"/>
   <body name="rec">
    {rec_joints}
    <inertial pos="0 0 0" mass="{m}" diaginertia="1e-3 1e-3 1e-3"/>
    <geom name="groove" type="capsule" fromto="0 {-w / 2} 0 0 {w / 2} 0" size="{r}"/>
    <geom name="shoulder_a" type="box" pos="0 {-(w + sl) / 2} 0" size="{sx} {sl / 2} {ro}"/>
    <geom name="shoulder_b" type="box" pos="0 {(w + sl) / 2} 0" size="{sx} {sl / 2} {ro}"/>
   </body>
  </body>
 </worldbody>
 <contact>
{pairs} </contact>
 <!-- The jaws are linked (a parallel gripper): they close symmetrically about the
      centreline, so a receptacle they capture is centred along Z. -->
 <equality><joint joint1="finger_lo" joint2="finger_up" polycoef="0 -1 0 0 0"/></equality>
 <actuator>{acts}</actuator>
</mujoco>"""


@functools.lru_cache(maxsize=8)
def capture_model(g: CaptureGeometry = CaptureGeometry()) -> mujoco.MjModel:
    """The compiled capture model of geometry ``g`` (cached per geometry)."""
    return mujoco.MjModel.from_xml_string(capture_xml(g))


#: qpos layout of the model: fingers (up, lo), mount (x, y, z), receptacle (x, y, z).
Q_FINGER, Q_MOUNT, Q_REC = slice(0, 2), slice(2, 5), slice(5, 8)


def _schedule(offsets_m: np.ndarray, g: CaptureGeometry, xp=np):
    """Controls (B, NSTEP, 5) of the approach and the close, and initial qpos (B, 8).

    Written for numpy or jax.numpy (``xp``) so both backends run one schedule.
    """
    t = xp.arange(NSTEP)
    a = xp.clip(t / APPROACH_STEPS, 0.0, 1.0)
    approach = APPROACH_IN * IN * 0.5 * (1 + xp.cos(np.pi * a))  # cosine ramp to 0
    c = xp.clip((t - APPROACH_STEPS) / CLOSE_STEPS, 0.0, 1.0)
    close = -_seat_open(g) * c  # target: the jaw centreline, so a stopped jaw presses at the limit
    B = offsets_m.shape[0]
    mount = offsets_m[:, None, :] + xp.stack([approach, 0 * t, 0 * t], axis=-1)[None]
    fingers = xp.stack([close, -close], axis=-1)[None].repeat(B, axis=0) if xp is np else \
        xp.broadcast_to(xp.stack([close, -close], axis=-1)[None], (B, NSTEP, 2))
    ctrl = xp.concatenate([mount, fingers], axis=-1)
    qpos0 = xp.concatenate([xp.zeros((B, 2)), mount[:, 0, :], xp.zeros((B, 3))], axis=-1)
    return ctrl, qpos0


def captured_from(qpos: np.ndarray, g: CaptureGeometry, xp=np) -> dict:
    """The capture decision and its measures from final positions (B, 8).

    Captured: the two seats are within ``GAP_TOL_IN`` of the groove diameter
    (a seat on a shoulder, or a finger jammed on a prong tip, is farther), and the
    groove centre lies inside the seat's play along X (between the prong walls)
    and the blade's play along Y (inside the groove), each widened by
    ``SEAT_TOL_IN`` for contact softness.
    """
    seat = _seat_open(g)
    gap = (seat + qpos[:, 0]) - (-seat + qpos[:, 1])
    rec = qpos[:, Q_REC]
    groove = qpos[:, Q_MOUNT] + rec
    play_x = (g.jaw_length_in - g.groove_diameter_in) / 2 + SEAT_TOL_IN
    play_y = (g.groove_width_in - g.thickness_in) / 2 + SEAT_TOL_IN
    seated = (xp.abs(groove[:, 0]) <= play_x * IN) & (xp.abs(groove[:, 1]) <= play_y * IN)
    closed = gap <= (g.groove_diameter_in + GAP_TOL_IN) * IN
    # Between the seats (not ridden over a finger): the linked jaws centre it.
    between = xp.abs(groove[:, 2]) <= (g.groove_diameter_in / 2 + SEAT_TOL_IN) * IN
    return {"captured": seated & closed & between, "displacement": rec, "mount_force": g.stiffness * rec,
            "finger_gap": gap, "groove_offset": groove}


def _result(out: dict) -> CaptureResult:
    return CaptureResult(**{k: np.asarray(v) for k, v in out.items()})


def close_fingers(offsets_in, g: CaptureGeometry = CaptureGeometry(), backend: str = "mujoco",
                  from_first_contact: bool = False, executor=None) -> CaptureResult:
    """Approach and close on receptacles offset from the nominal grasp.

    Args:
        offsets_in: (B, 3) or (3,) receptacle offsets from the nominal grasp in the
            tool frame (X range, Y along the receptacle axis, Z closing) [in].
        g: Geometry, contact and drive.
        backend: ``"mujoco"`` (the C engine, ``mujoco.rollout`` on host threads)
            or ``"mjx"`` (one jitted, vmapped rollout).
        from_first_contact: C engine only: start each rollout where its first
            contact becomes possible, from the contact-free trajectory that every
            offset shares until then (:func:`free_prefix_steps`). The same
            physics in fewer steps: the capture decisions are the full rollout's,
            the final state equal to rounding.
        executor: With ``from_first_contact``: a thread-based
            ``concurrent.futures.Executor`` whose threads run the rollouts, each
            on its own thread, instead of a rollout thread pool per call (the
            batch is cut into pieces for the cores this process may use).

    Returns:
        The :class:`CaptureResult` of each offset (SI units).

    Raises:
        ValueError: For an unknown backend or a badly shaped offset array.
    """
    offsets = np.atleast_2d(np.asarray(offsets_in, dtype=float))
    if offsets.ndim != 2 or offsets.shape[1] != 3:
        raise ValueError(f"offsets must be (B, 3) inches, got shape {np.shape(offsets_in)}")
    if backend == "mujoco":
        return _result(_close_native(offsets * IN, g, from_first_contact, executor))
    if backend == "mjx":
        return _result(_close_mjx(offsets * IN, g))
    raise ValueError(f"backend {backend!r}: expected mjx or mujoco")


def _close_native(offsets_m: np.ndarray, g: CaptureGeometry, from_first_contact: bool = False,
                  executor=None) -> dict:
    """The C engine: every offset's open-loop rollout on host threads (from its first
    possible contact with ``from_first_contact``, see :func:`free_prefix_steps`; on the
    threads of ``executor`` if given)."""
    from mujoco import rollout  # part of mujoco; imported here as only this backend uses it

    m = capture_model(g)
    ctrl, qpos0 = _schedule(offsets_m, g)
    B = offsets_m.shape[0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nthread = max(1, min(B, _cpu_count()))
    datas = [mujoco.MjData(m) for _ in range(nthread)] if executor is None else None
    if not from_first_contact:
        d = mujoco.MjData(m)
        state0 = np.zeros((B, mujoco.mj_stateSize(m, spec)))
        for i in range(B):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos0[i]
            mujoco.mj_getState(m, d, state0[i], spec)
        state, _ = rollout.rollout(m, datas, state0, ctrl)
        # Full-physics state: time, then qpos (nq), qvel, ...
        return captured_from(state[:, -1, 1:1 + m.nq], g)
    free = _free_trajectory(g)
    # At least the last step runs (a rollout of no steps reports no state).
    start = np.minimum(free_prefix_steps(offsets_m, g), NSTEP - 1)
    # Rollouts that start within FREE_PREFIX_BUCKET steps of each other run as one batch
    # from the earliest of their starts (a rollout has one step count).
    start = (start // FREE_PREFIX_BUCKET) * FREE_PREFIX_BUCKET
    qpos = np.zeros((B, m.nq))

    def run(sel, s, ro, datas):
        state0 = np.repeat(free["state"][s][None], len(sel), axis=0)
        # Until then the only difference between offsets is where the mount is.
        state0[:, 1 + Q_MOUNT.start:1 + Q_MOUNT.stop] += offsets_m[sel]
        warm = np.repeat(free["warmstart"][s][None], len(sel), axis=0)
        state, _ = ro.rollout(m, datas, state0, ctrl[sel, s:], initial_warmstart=warm)
        qpos[sel] = state[:, -1, 1:1 + m.nq]

    groups = [(np.flatnonzero(start == s), s) for s in np.unique(start)]
    if executor is None:
        for sel, s in groups:
            n = max(1, min(len(sel), nthread))
            with rollout.Rollout(nthread=n if n > 1 else 0) as ro:
                run(sel, s, ro, datas[:n])
    else:
        # Each task on its executor thread (MuJoCo releases the GIL while it steps):
        # the groups and their pieces balance across the threads without a barrier each.
        piece = max(1, -(-B // (CLOSE_TASKS_PER_THREAD * nthread)))

        def task(sel, s):
            with rollout.Rollout(nthread=0) as ro:
                run(sel, s, ro, [_thread_data(m)])

        futures = [executor.submit(task, sel[i:i + piece], s) for sel, s in groups for i in range(0, len(sel), piece)]
        for f in futures:
            f.result()
    return captured_from(qpos, g)


_THREAD_DATA = threading.local()


def _thread_data(m: mujoco.MjModel) -> mujoco.MjData:
    """An ``MjData`` of ``m`` for this thread, kept for its next close (a rollout
    overwrites every input of it)."""
    cache = getattr(_THREAD_DATA, "by_model", None)
    if cache is None:
        cache = _THREAD_DATA.by_model = {}
    d = cache.get(id(m))
    if d is None or d.model is not m:
        d = cache[id(m)] = mujoco.MjData(m)
    return d


#: Pieces per executor thread that a batch of closes is cut into (at most; every
#: start group is at least one). choice: 4, so that a thread whose core is free
#: takes over from one whose core is busy with other work.
CLOSE_TASKS_PER_THREAD = 4


#: Growth [m] of every geom's bounding box in the contact-free test of
#: :func:`free_prefix_steps`. choice: 0.1 mm, twelve orders of magnitude above the
#: rounding of the shifted shared trajectory (1e-16 m), so the test stays
#: conservative; the closing fingers cover it in under a step (0.24 mm a step).
FREE_PREFIX_MARGIN = 1e-4
#: Starts of the shortened rollouts are rounded down to a multiple of this many
#: steps, so that the offsets of one close batch run as a few rollout calls.
#: choice: 5 steps (1 % of a close); the paper's closes start within 35 steps of
#: each other, so a batch is under ten calls.
FREE_PREFIX_BUCKET = 5


@functools.lru_cache(maxsize=8)
def _free_trajectory(g: CaptureGeometry) -> dict:
    """The close of a receptacle at the nominal grasp with contacts switched off.

    Before the first contact the mount, the receptacle on its springs and the
    fingers move the same for every offset: the mount servo and the springs are
    linear and act on differences of positions, and the slide joints keep every
    body's orientation, so an offset only shifts the mount. Per step ``t`` of the
    schedule: ``state`` (full physics) and ``warmstart`` before the step, and the
    world bounding box (``centre``, ``half``) of every geom at the kinematics the
    step's collision pass would see.
    """
    m = capture_model(g).__copy__()
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    ctrl, qpos0 = _schedule(np.zeros((1, 3)), g)
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0[0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((NSTEP, mujoco.mj_stateSize(m, spec)))
    warm = np.zeros((NSTEP, m.nv))
    centre = np.zeros((NSTEP, m.ngeom, 3))
    half = np.zeros((NSTEP, m.ngeom, 3))
    box_c, box_h = m.geom_aabb[:, :3], m.geom_aabb[:, 3:]
    for t in range(NSTEP):
        mujoco.mj_getState(m, d, state[t], spec)
        warm[t] = d.qacc_warmstart
        d.ctrl[:] = ctrl[0, t]
        mujoco.mj_step(m, d)  # its kinematics are those before the step's integration
        rot = d.geom_xmat.reshape(-1, 3, 3)
        centre[t] = d.geom_xpos + np.einsum("gij,gj->gi", rot, box_c)
        half[t] = np.einsum("gij,gj->gi", np.abs(rot), box_h)
    return {"state": state, "warmstart": warm, "centre": centre, "half": half}


def free_prefix_steps(offsets_m: np.ndarray, g: CaptureGeometry = CaptureGeometry()) -> np.ndarray:
    """Steps of the close that cannot touch anything, per offset (B,) [0, NSTEP].

    Conservative: a contact pair can only touch where the world bounding boxes of
    its two geoms, each grown by ``FREE_PREFIX_MARGIN`` and the pair's margin,
    overlap on the shared contact-free trajectory shifted by the offset
    (:func:`_free_trajectory`); the result is the first step at which any pair's
    boxes overlap. Every earlier step is contact-free, so the rollout may start
    there from the shared trajectory's state.

    Args:
        offsets_m: (B, 3) receptacle offsets from the nominal grasp, tool frame [m].
        g: Geometry, contact and drive.
    """
    m = capture_model(g)
    free = _free_trajectory(g)
    rec = m.body("rec").id
    g1, g2 = m.pair_geom1, m.pair_geom2
    # Sign of the offset in (geom1 - geom2): the receptacle's geoms move with the mount.
    sign = (m.geom_bodyid[g2] == rec).astype(float) - (m.geom_bodyid[g1] == rec).astype(float)
    gap = free["centre"][:, g1] - free["centre"][:, g2]  # (T, P, 3)
    reach = free["half"][:, g1] + free["half"][:, g2] + (2 * FREE_PREFIX_MARGIN + m.pair_margin)[None, :, None]
    off = np.asarray(offsets_m, float)
    first = np.full(len(off), NSTEP)
    if len(off) == 0:
        return first
    # Steps at which a pair's boxes can overlap for some offset inside the batch's own
    # bounding box; only those are tested offset by offset.
    lo = np.minimum(sign[:, None] * off.min(0), sign[:, None] * off.max(0))  # (P, 3)
    hi = np.maximum(sign[:, None] * off.min(0), sign[:, None] * off.max(0))
    candidate = np.all((gap - reach <= hi[None]) & (gap + reach >= lo[None]), axis=-1)  # (T, P)
    for p in np.flatnonzero(candidate.any(axis=0)):
        steps = np.flatnonzero(candidate[:, p])
        touch = np.all(np.abs(gap[None, steps, p] - sign[p] * off[:, None]) <= reach[None, steps, p], axis=-1)
        hit = touch.any(axis=1)
        first[hit] = np.minimum(first[hit], steps[np.argmax(touch[hit], axis=1)])
    return first


def _cpu_count() -> int:
    return host_device_count()


@functools.lru_cache(maxsize=4)
def _mjx_rollout(g: CaptureGeometry):
    """The jitted MJX rollout of geometry ``g``: offsets (B, 3) [m] -> final qpos (B, 8)."""
    # JAX and MJX load here: the C-engine path and the command's --help do not need them.
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(capture_model(g))

    def one(ctrl, qpos0):
        d = mjx.make_data(mx).replace(qpos=qpos0)

        def step(d, u):
            return mjx.step(mx, d.replace(ctrl=u)), None

        d, _ = jax.lax.scan(step, d, ctrl)
        return d.qpos

    @jax.jit
    def run(offsets_m):
        ctrl, qpos0 = _schedule(offsets_m, g, xp=jnp)
        return jax.vmap(one)(ctrl, qpos0)

    return run


def _close_mjx(offsets_m: np.ndarray, g: CaptureGeometry) -> dict:
    qpos = np.asarray(_mjx_rollout(g)(offsets_m))
    return captured_from(qpos, g)


#: Paper's capture half-widths per tool axis [in] (§3: +/-0.55 X, +/-0.25 Y, +/-0.8 Z).
PAPER_HALF_WIDTH_IN = {"X": C.CAPTURE_MARGIN_X_IN, "Y": C.CAPTURE_MARGIN_Y_IN, "Z": C.CAPTURE_MARGIN_Z_IN}
#: Sweep of the offset magnitude per axis and sign [in]. choice: 0.025 in steps
#: (5 % of the smallest half-width) out to 1.5 in, past every half-width.
SWEEP_STEP_IN, SWEEP_MAX_IN = 0.025, 1.5


def sweep_offsets(step_in: float = SWEEP_STEP_IN, max_in: float = SWEEP_MAX_IN):
    """Offsets (6N, 3) [in] along each axis and sign, and their (axis, sign, magnitude)."""
    mags = np.arange(0.0, max_in + step_in / 2, step_in)
    offs, labels = [], []
    for a, axis in enumerate("XYZ"):
        for sign in (1, -1):
            o = np.zeros((len(mags), 3))
            o[:, a] = sign * mags
            offs.append(o)
            labels += [(axis, sign, m) for m in mags]
    return np.concatenate(offs), labels


def capture_zone(g: CaptureGeometry = CaptureGeometry(), backend: str = "mujoco",
                 step_in: float = SWEEP_STEP_IN, max_in: float = SWEEP_MAX_IN):
    """Measure the capture zone: the half-width along each tool axis and sign.

    The half-width is the largest offset still captured with every smaller offset
    on that ray captured too (a grid of ``step_in``), so an isolated capture past
    a jam does not widen the zone.

    Returns:
        ``(zone, sweep)``: ``zone`` a DataFrame with columns ``axis``, ``sign``,
        ``half_width_in``, ``paper_in``; ``sweep`` one row per offset with
        ``axis``, ``sign``, ``offset_in``, ``captured``, ``displacement_in``
        and ``mount_force_n``.
    """
    import pandas as pd  # a dependency of the package; only the sweep tables need it

    offs, labels = sweep_offsets(step_in, max_in)
    r = close_fingers(offs, g, backend)
    sweep = pd.DataFrame({
        "axis": [a for a, _, _ in labels], "sign": [s for _, s, _ in labels],
        "offset_in": [m for _, _, m in labels], "captured": r.captured.astype(bool),
        "displacement_in": np.linalg.norm(r.displacement, axis=1) / IN,
        "mount_force_n": np.linalg.norm(r.mount_force, axis=1)})
    rows = []
    for (axis, sign), grp in sweep.groupby(["axis", "sign"], sort=False):
        ok = grp["captured"].to_numpy()
        n = len(ok) if ok.all() else int(np.argmin(ok))
        rows.append({"axis": axis, "sign": "+" if sign > 0 else "-",
                     "half_width_in": float(grp["offset_in"].iloc[n - 1]) if n else 0.0,
                     "paper_in": PAPER_HALF_WIDTH_IN[axis]})
    return pd.DataFrame(rows), sweep


def plot_capture_zone(sweep, zone, path: str) -> str:
    """Figure of capture against offset, one panel per tool axis; returns ``path``."""
    # matplotlib loads here, with the headless Agg backend: the physics does not need it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(6, 6), sharex=True)
    for ax, axis in zip(axes, "XYZ"):
        rows = sweep[sweep["axis"] == axis]
        off = rows["offset_in"] * rows["sign"]
        ax.scatter(off, rows["captured"].astype(int), s=8, c=rows["captured"].map({True: "C2", False: "C3"}))
        paper = PAPER_HALF_WIDTH_IN[axis]
        ax.axvspan(-paper, paper, color="0.85", zorder=0, label=f"paper +/-{paper:.2f} in")
        for _, z in zone[zone["axis"] == axis].iterrows():
            ax.axvline((1 if z["sign"] == "+" else -1) * z["half_width_in"], color="C0", lw=1)
        ax.set_yticks([0, 1], ["missed", "captured"])
        ax.set_ylabel(f"tool {axis}")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("receptacle offset from the nominal grasp [in]")
    fig.suptitle("Capture against offset (contact physics); blue: measured half-widths", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
