"""The pipeline's planar pose estimator (OpenCV's IPPE) in pure JAX.

:mod:`asal_batch.vision.pipeline` solves the target pose with
``cv2.solvePnPGeneric`` and ``SOLVEPNP_IPPE``; :func:`planar_pose` is a
transcription of that estimator for the nominal dot pattern, jit-, vmap- and
differentiation-safe, so the dot-level camera model
(:mod:`asal_batch.sensing.dot_model`) turns dot errors into pose errors the way
the real estimator does, without a rendered image. Its steps: the model is
centred on its dot centroid, the homography estimated (:func:`_homography`),
both IPPE rotations read off its Jacobian (:func:`_ippe_rotations`), each given
its least-squares translation (:func:`_plane_translation`), and the pose of the
smaller reprojection error kept.
"""

from __future__ import annotations

import jax.numpy as jnp

from asal_batch.sensing.camera import project
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.target import DOT_UV


def _normalise_isotropic(d):
    """Hartley normalisation of 2-D points: ``(normalised points, T, T^-1)``."""
    n = d.shape[0]
    m = jnp.mean(d, axis=0)
    c = d - m
    beta = jnp.sqrt(2.0 * n / jnp.maximum(jnp.sum(c * c), float_tiny(d)))
    one, zero = jnp.ones((), d.dtype), jnp.zeros((), d.dtype)
    t = jnp.array([[1.0 / beta, zero, m[0]], [zero, 1.0 / beta, m[1]], [zero, zero, one]])
    ti = jnp.array([[beta, zero, -beta * m[0]], [zero, beta, -beta * m[1]], [zero, zero, one]])
    return c * beta, t, ti


def _homography(obj, img):
    """Planar homography from model (u, v) to normalised image points.

    The direct least-squares estimate of Harker and O'Leary on isotropically
    normalised data, the estimator OpenCV's IPPE uses: the last row of H is the
    eigenvector of the smallest eigenvalue of a reduced 3x3 system, the rest
    follows linearly. Returns H with ``H[2, 2] = 1``.
    """
    a, _, tai = _normalise_isotropic(obj)
    b, tb, _ = _normalise_isotropic(img)
    c1, c2 = -b[:, 0] * a[:, 0], -b[:, 0] * a[:, 1]
    c3, c4 = -b[:, 1] * a[:, 0], -b[:, 1] * a[:, 1]
    m1, m2, m3, m4 = jnp.mean(c1), jnp.mean(c2), jnp.mean(c3), jnp.mean(c4)
    mx = jnp.stack([c1 - m1, c2 - m2, -b[:, 0]], axis=-1)
    my = jnp.stack([c3 - m3, c4 - m4, -b[:, 1]], axis=-1)
    pp = jnp.linalg.solve(a.T @ a, a.T)  # (2, n)
    bx, by = pp @ mx, pp @ my  # (2, 3)
    d = jnp.concatenate([mx - a @ bx, my - a @ by], axis=0)
    _, vecs = jnp.linalg.eigh(d.T @ d)
    h789 = vecs[:, 0]  # smallest eigenvalue first
    h12, h45 = -bx @ h789, -by @ h789
    h3 = -(m1 * h789[0] + m2 * h789[1])
    h6 = -(m3 * h789[0] + m4 * h789[1])
    h = jnp.array([[h12[0], h12[1], h3], [h45[0], h45[1], h6], [h789[0], h789[1], h789[2]]])
    h = tb @ h @ tai
    return h / h[2, 2]


def _rotate_to_z(a):
    """Rotation taking the unit vector along ``a`` to +z (the sphere's shortest turn)."""
    a = a / jnp.linalg.norm(a)
    ax, ay, az = a[0], a[1], a[2]
    d = 1.0 / (1.0 + az)  # a points toward +z here (a ray in front of the camera)
    return jnp.array([[1.0 - ax * ax * d, -ax * ay * d, -ax],
                      [-ax * ay * d, 1.0 - ay * ay * d, -ay],
                      [ax, ay, 1.0 - (ax * ax + ay * ay) * d]])


def _ippe_rotations(jac, v):
    """The two rotations IPPE reads off the homography's Jacobian at the model origin.

    Infinitesimal plane-based pose estimation (Collins and Bartoli 2014): with
    ``jac`` the 2x2 Jacobian of the homography at the origin and ``v`` the
    origin's normalised image point, the first two columns of the rotation
    follow in closed form up to the sign of their z components, which is the
    planar two-fold ambiguity.
    """
    rv = _rotate_to_z(jnp.array([v[0], v[1], jnp.ones((), v.dtype)])).T
    b = jnp.array([[rv[0, 0] - v[0] * rv[2, 0], rv[0, 1] - v[0] * rv[2, 1]],
                   [rv[1, 0] - v[1] * rv[2, 0], rv[1, 1] - v[1] * rv[2, 1]]])
    a = jnp.linalg.solve(b, jac)
    ata = a @ a.T
    gamma = jnp.sqrt(0.5 * (ata[0, 0] + ata[1, 1]
                            + jnp.sqrt((ata[0, 0] - ata[1, 1]) ** 2 + 4.0 * ata[0, 1] ** 2)))
    r = a / gamma
    tiny = float_tiny(r)
    b0 = jnp.sqrt(jnp.maximum(1.0 - r[0, 0] ** 2 - r[1, 0] ** 2, tiny))
    b1 = jnp.sqrt(jnp.maximum(1.0 - r[0, 1] ** 2 - r[1, 1] ** 2, tiny))
    b1 = jnp.where(-r[0, 0] * r[0, 1] - r[1, 0] * r[1, 1] < 0.0, -b1, b1)
    det = r[0, 0] * r[1, 1] - r[0, 1] * r[1, 0]

    def full(s):
        c0 = jnp.array([r[0, 0], r[1, 0], s * b0])
        c1 = jnp.array([r[0, 1], r[1, 1], s * b1])
        c2 = jnp.array([s * (b1 * r[1, 0] - b0 * r[1, 1]), s * (b0 * r[0, 1] - b1 * r[0, 0]), det])
        return rv @ jnp.stack([c0, c1, c2], axis=-1)

    return full(1.0), full(-1.0)


def _plane_translation(obj, img, rot):
    """Least-squares translation of a planar pose given its rotation (linear in t)."""
    n = obj.shape[0]
    pr = obj[:, 0:1] * rot[:, 0] + obj[:, 1:2] * rot[:, 1]  # (n, 3) rotated model points
    zeros, ones = jnp.zeros(n, obj.dtype), jnp.ones(n, obj.dtype)
    rows = jnp.concatenate([jnp.stack([ones, zeros, -img[:, 0]], axis=-1),
                            jnp.stack([zeros, ones, -img[:, 1]], axis=-1)], axis=0)
    rhs = jnp.concatenate([img[:, 0] * pr[:, 2] - pr[:, 0], img[:, 1] * pr[:, 2] - pr[:, 1]])
    return jnp.linalg.solve(rows.T @ rows, rows.T @ rhs)


def planar_pose_branches(img):
    """Both IPPE poses of the nominal dot pattern (see :func:`planar_pose`).

    Args:
        img: (n_dots, 2) normalised image points of the dots.

    Returns:
        ``(t_a, e_a, t_b, e_b)``: each branch's target centre in the camera
        frame (3,) [m] and RMS reprojection error (normalised units). The
        pipeline keeps the branch of the smaller error; when the two errors
        are close (a fabricated pattern seen nearly face-on) centroid noise
        decides, and the kept position jumps by the branches' separation.
    """
    img = jnp.asarray(img)
    dtype = jnp.result_type(img, jnp.float32)
    img = img.astype(dtype)
    uv = jnp.asarray(DOT_UV, dtype)
    centroid = jnp.mean(uv, axis=0)
    obj = uv - centroid
    h = _homography(obj, img)
    jac = jnp.array([[h[0, 0] - h[2, 0] * h[0, 2], h[0, 1] - h[2, 1] * h[0, 2]],
                     [h[1, 0] - h[2, 0] * h[1, 2], h[1, 1] - h[2, 1] * h[1, 2]]])
    n = obj.shape[0]

    def solve(rot):
        t = _plane_translation(obj, img, rot)
        pts = obj[:, 0:1] * rot[:, 0] + obj[:, 1:2] * rot[:, 1] + t
        e = project(pts) - img
        # Back to the model frame: the canonical origin is the dot centroid.
        return t - rot[:, :2] @ centroid, jnp.sqrt(jnp.sum(e * e) / (2.0 * n))

    ra, rb = _ippe_rotations(jac, h[:2, 2])
    ta, ea = solve(ra)
    tb, eb = solve(rb)
    return ta, ea, tb, eb


def planar_pose(img):
    """The pipeline's planar pose of the nominal dot pattern from normalised image points.

    A pure-JAX transcription of the estimator :mod:`asal_batch.vision.pipeline`
    calls (``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE``): the model is
    centred on its dot centroid, the homography estimated (:func:`_homography`),
    both IPPE rotations read off it, each given its least-squares translation,
    and the pose of the smaller reprojection error kept. Fed the exact images
    of a fabricated target's dots it returns what the pipeline would report
    from perfect centroids, so fabrication errors become pose errors the way
    the real estimator turns them, without a rendered image.

    Args:
        img: (n_dots, 2) normalised image points of the dots, :data:`~asal_batch.sensing.target.DOT_UV` order.

    Returns:
        ``(position, rms)``: the target centre (the model origin) in the camera
        frame (3,) [m] and the RMS reprojection error of the kept pose in
        normalised units, as OpenCV reports it (``sqrt(sum |e_i|^2 / (2 n))``;
        multiply by f for pixels).
    """
    ta, ea, tb, eb = planar_pose_branches(img)
    first = ea <= eb
    return jnp.where(first, ta, tb), jnp.where(first, ea, eb)
