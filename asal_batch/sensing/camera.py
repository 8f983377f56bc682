"""Pinhole model of the end-effector CCD camera (paper §1.2, §3), pure JAX.

Frame convention (OpenCV): camera x to the image right, y to the image bottom,
z forward along the optical axis. A camera pose is ``(cam_pos, cam_rot)``:
``cam_pos`` (3,) is the optical centre in world, and the COLUMNS of
``cam_rot`` (3, 3) are the camera x, y, z axes expressed in world. Hence
``p_cam = cam_rot.T @ (p_world - cam_pos)``.

Pixel coordinates put the centre of the top-left pixel at (0, 0); the image
spans [-0.5, W - 0.5] x [-0.5, H - 0.5] and the principal point is the image
centre ((W - 1) / 2, (H - 1) / 2). The lens has no distortion: the paper gives
none and the ``vision`` sensor renders with MuJoCo's ideal pinhole.

All functions broadcast over leading dimensions and are jit/vmap-safe.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from asal_batch import constants as C


class CameraIntrinsics(NamedTuple):
    """Pinhole intrinsics in pixels (square pixels, no distortion).

    Attributes:
        f_px: Focal length [px].
        cx: Principal point, column [px].
        cy: Principal point, row [px].
        width: Image width [px].
        height: Image height [px].
    """

    f_px: float
    cx: float
    cy: float
    width: float
    height: float


def intrinsics(lens: str = C.DEFAULT_LENS) -> CameraIntrinsics:
    """Intrinsics of the ASAL camera with a given lens.

    Args:
        lens: Lens key of ``constants.LENS_FOCAL_MM`` (``"12mm"`` or ``"6mm"``).

    Returns:
        The camera's :class:`CameraIntrinsics` (Python floats, so the tuple can
        be closed over as static configuration or passed as a traced pytree).

    Raises:
        ValueError: For an unknown lens.
    """
    width = float(C.IMAGE_WIDTH_PX)
    height = float(C.IMAGE_HEIGHT_PX)
    return CameraIntrinsics(
        f_px=float(C.focal_px(lens)),
        cx=(width - 1.0) / 2.0,
        cy=(height - 1.0) / 2.0,
        width=width,
        height=height,
    )


def field_of_view_deg(intr: CameraIntrinsics) -> tuple[float, float]:
    """Full horizontal and vertical field of view of the intrinsics [deg].

    Args:
        intr: Camera intrinsics (Python floats).

    Returns:
        ``(fovx, fovy)`` in degrees; ``fovy`` is what MuJoCo's camera takes.
    """
    fovx = 2.0 * math.degrees(math.atan(intr.width / 2.0 / intr.f_px))
    fovy = 2.0 * math.degrees(math.atan(intr.height / 2.0 / intr.f_px))
    return fovx, fovy


def world_to_camera(p_world, cam_pos, cam_rot):
    """Express world points in the camera frame.

    Args:
        p_world: Points, shape (..., 3) [m].
        cam_pos: Optical centre in world, shape (..., 3) [m].
        cam_rot: Camera rotation, columns = camera axes in world, (..., 3, 3).

    Returns:
        Points in the camera frame, shape (..., 3) [m].
    """
    d = jnp.asarray(p_world) - jnp.asarray(cam_pos)
    # Row vector times R equals R^T times column vector: no transpose needed.
    return jnp.matmul(d[..., None, :], jnp.asarray(cam_rot))[..., 0, :]


def vector_to_camera(v_world, cam_rot):
    """Express world directions (not points) in the camera frame.

    Args:
        v_world: Vectors, shape (..., 3).
        cam_rot: Camera rotation, columns = camera axes in world, (..., 3, 3).

    Returns:
        The vectors in camera coordinates, shape (..., 3).
    """
    return jnp.matmul(jnp.asarray(v_world)[..., None, :], jnp.asarray(cam_rot))[..., 0, :]


def camera_to_world(p_cam, cam_pos, cam_rot):
    """Express camera-frame points in world (inverse of :func:`world_to_camera`).

    Args:
        p_cam: Points in the camera frame, shape (..., 3) [m].
        cam_pos: Optical centre in world, shape (..., 3) [m].
        cam_rot: Camera rotation, columns = camera axes in world, (..., 3, 3).

    Returns:
        World points, shape (..., 3) [m].
    """
    return jnp.asarray(cam_pos) + jnp.matmul(jnp.asarray(cam_rot), jnp.asarray(p_cam)[..., None])[..., 0]


def project(p_cam, intr: CameraIntrinsics | None = None):
    """Pinhole projection of camera-frame points: pixels, or normalised image coordinates.

    Every point the camera model projects goes through here. With intrinsics
    it gives pixels, ``(cx + f * x / z, cy + f * y / z)``; without, the
    normalised image coordinates ``(x / z, y / z)`` (pixels = f * these +
    principal point) that the planar pose solver works in. The pixel form
    multiplies by ``f`` before dividing by ``z`` rather than scaling the
    normalised coordinates, so each form is the exact float operation order
    its callers rely on.

    No guard against ``z <= 0``: points behind the camera give meaningless (or
    infinite) coordinates, and callers that may see them must mask on ``z > 0``.

    Args:
        p_cam: Points in the camera frame, shape (..., 3) [m].
        intr: Camera intrinsics; None: normalised image coordinates.

    Returns:
        ``(column, row)`` pixel coordinates, or ``(x / z, y / z)`` without
        intrinsics, shape (..., 2).
    """
    p = jnp.asarray(p_cam)
    if intr is None:
        return p[..., :2] / p[..., 2:3]
    z = p[..., 2]
    col = intr.cx + intr.f_px * p[..., 0] / z
    row = intr.cy + intr.f_px * p[..., 1] / z
    return jnp.stack([col, row], axis=-1)


def rotation_from_mujoco(cam_xmat):
    """Convert a MuJoCo camera orientation to this module's OpenCV convention.

    MuJoCo cameras look along their -z with y up; OpenCV looks along +z with y
    down, so the y and z columns change sign.

    Args:
        cam_xmat: MuJoCo ``data.cam_xmat`` of one camera, shape (..., 9) or
            (..., 3, 3), columns = MuJoCo camera axes in world.

    Returns:
        ``cam_rot`` (..., 3, 3) with columns = OpenCV camera axes in world.
    """
    m = jnp.asarray(cam_xmat)
    if m.shape[-1] == 9:
        m = m.reshape(m.shape[:-1] + (3, 3))
    flip = jnp.asarray([1.0, -1.0, -1.0], dtype=m.dtype)
    return m * flip
