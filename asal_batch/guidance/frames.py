"""Tool-frame kinematics of the controller: rotations, the camera-aiming pitch,
where the robot really puts the tool, and the camera mount (paper §3, §5.1).

All poses are in the install frame (the strut's nominal goal tool frame).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch.truss.geometry import aim_pitch

IN = C.INCH
#: Half the end-effector length: tool origin to each finger pair's capture centre [m].
H = C.END_EFFECTOR_LENGTH / 2
SIDE_SIGN = jnp.array([1.0, -1.0])  # left end at +Y, right end at -Y
#: Camera mounting in the tool frame (nominal): position and OpenCV axes.
CAM_POS = np.array([[-C.CAMERA_SETBACK_IN * IN, s * C.CAMERA_Y, C.CAMERA_HEIGHT_IN * IN] for s in (1.0, -1.0)])
CAM_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: right=-Y, down=-Z, fwd=+X


def rotvec(w):
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = jnp.sqrt(jnp.sum(w * w) + 1e-30)
    k = w / th
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(th) * kx + (1 - jnp.cos(th)) * (kx @ kx)


def rot_x(a):
    """Rotation by ``a`` about the tool X axis (roll)."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a):
    """Rotation by ``a`` about the tool Z axis (yaw)."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pitch_up(a):
    """Tool pitch raising the camera axis by ``a`` (see geometry.pitch_matrix)."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def aim(range_m):
    """Camera-aiming pitch [rad] at a tool range [m] (smooth fit of geometry.aim_pitch)."""
    # aim_pitch is a fixed-point solve in numpy; tabulate it for JAX.
    return jnp.interp(range_m, _AIM_R, _AIM_P)


_AIM_R = np.linspace(*C.AIM_TABLE_RANGE_IN, 200) * IN
_AIM_P = np.array([aim_pitch(r / IN) for r in _AIM_R])


def robot_field(params, p):
    """The smooth part of the arm's absolute positioning error at a commanded position.

    A stationary random field over the workspace with a Gaussian covariance,
    ``sigma^2 exp(-d^2 / (2 L^2))`` per axis, as a sum of random Fourier features
    drawn per episode (``episode.sample_episode``): wave vectors ``w ~ N(0, I / L^2)``,
    phases uniform, amplitudes ``N(0, sigma^2)``. Its value has standard deviation
    ``robot_field_sigma`` per axis anywhere; two positions ``d`` apart differ by
    ``sigma sqrt(2 (1 - exp(-d^2 / 2 L^2)))`` per axis, about ``sigma d / L`` for
    ``d << L``. This is the part of the arm's inaccuracy that relative vision
    guidance does not remove: the blind grasp moves from pose E carry it.

    Args:
        params: Episode parameters (``robot_field_freq``, ``_phase``, ``_amp``).
        p: Commanded position(s) in the install frame, (..., 3) [m].

    Returns:
        The position error, (..., 3) [m].
    """
    n = params.robot_field_phase.shape[-1]
    c = jnp.cos(jnp.asarray(p) @ params.robot_field_freq.T + params.robot_field_phase)
    return jnp.sqrt(2.0 / n) * c @ params.robot_field_amp


def robot_true_pose(params, p_cmd, r_cmd, key, move_sigma):
    """Where the robot really puts the tool for a commanded pose.

    The absolute positioning error is a rigid error of the robot's frame (bias per
    episode), plus the error field that varies smoothly over the workspace
    (:func:`robot_field`), plus fresh repeatability noise each move.
    """
    rb = rotvec(params.robot_bias[3:])
    p = rb @ p_cmd + params.robot_bias[:3] + robot_field(params, p_cmd) \
        + move_sigma * jax.random.normal(key, (3,))
    return p, rb @ r_cmd


def camera_true(params, p_tool, r_tool, side):
    """True camera pose: the tool pose times the nominal mount times its error."""
    mount = params.cam_mount[side]
    pos = p_tool + r_tool @ (jnp.asarray(CAM_POS)[side] + mount[:3])
    rot = r_tool @ rotvec(mount[3:]) @ CAM_ROT
    return pos, rot
