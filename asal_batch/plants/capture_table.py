"""The capture zone of the contact physics as a table the batched plant can read.

The contact model of :mod:`asal_batch.plants.capture` decides one close in about
1 ms of C-engine time (400 contact steps); run inline in the MJX episode plant, it
would cost every episode a rollout per finger pair and slot, under ``vmap`` even
for the slots that close nothing. What a close needs from it is small: whether
the receptacle's offset from the nominal grasp lies inside the region the
physics captures, and how far inside. That region is star-shaped about the
nominal grasp (every offset between a captured one and the centre is captured,
which the ray sweeps of ``asal-batch capture-zone`` confirm), so it is held as
its boundary radius over directions:

* offsets are scaled per tool axis by the paper's half-widths
  (:data:`SCALE_IN`, ±0.55 X, ±0.25 Y, ±0.8 Z), where the zone is nearly a unit
  ball and a direction grid resolves it evenly;
* a direction is (``theta``, ``psi``): ``theta`` from +X (the approach
  direction, which the physics does not treat symmetrically), ``psi`` from +Y
  toward +Z in the YZ plane; the model is mirror-symmetric in Y (shoulders on
  both sides) and in Z (linked jaws), so ``psi`` spans a quarter turn and
  ``|y|``, ``|z|`` index it;
* along each ray the C engine finds the first offset it fails to capture: a
  scan in steps of :data:`SCAN_STEP`, then :data:`BISECTIONS` halvings of the
  bracket (resolution 0.0016 scaled, under 0.0013 in on every axis).

The MJX plant interpolates the radius bilinearly; the C-engine plant runs the
contact physics itself at every close and uses the table only for the limit
state's distance (:func:`capture_margin`). Tables are cached per geometry in
memory and on disk (``$XDG_CACHE_HOME/asal_batch/capture``; a few seconds to
build).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np

from asal_batch import constants as C
from asal_batch.plants import capture as K

#: Scale of each tool axis [in]: the paper's capture half-widths (§3).
SCALE_IN = np.array([C.CAPTURE_MARGIN_X_IN, C.CAPTURE_MARGIN_Y_IN, C.CAPTURE_MARGIN_Z_IN])
#: Direction grid. choice: 10 deg steps in both angles (19 x 10 rays); at the
#: zone's corners (the X-Z diagonals) a 10 deg chord moves the interpolated
#: boundary by under 0.02 scaled.
N_THETA, N_PSI = 19, 10
#: Ray scan: step [scaled units] and farthest offset. choice: 0.1 steps to 2.5,
#: past every half-width the physics gives at the paper's geometry (about 1.0)
#: and at twice its chamfer.
SCAN_STEP, SCAN_MAX = 0.1, 2.5
#: Halvings of the bracket around the first miss. choice: 6, 0.1 / 64 = 0.0016.
BISECTIONS = 6
#: Version of the table's recipe, part of the disk cache key: bump it when the
#: contact model or the recipe changes, so stale tables are not read.
TABLE_VERSION = 1


def ray_directions() -> np.ndarray:
    """Unit directions (N_THETA, N_PSI, 3) of the table's rays in scaled coordinates."""
    th = np.linspace(0.0, np.pi, N_THETA)[:, None]
    ps = np.linspace(0.0, np.pi / 2, N_PSI)[None, :]
    return np.stack([np.cos(th) + 0 * ps, np.sin(th) * np.cos(ps), np.sin(th) * np.sin(ps)], axis=-1)


def _first_miss(g: K.CaptureGeometry, dirs: np.ndarray) -> np.ndarray:
    """Scaled radius of the first offset the C engine misses along each ray (R, 3)."""
    steps = np.arange(1, int(round(SCAN_MAX / SCAN_STEP)) + 1) * SCAN_STEP
    offs = (steps[None, :, None] * dirs[:, None, :] * SCALE_IN).reshape(-1, 3)
    ok = K.close_fingers(offs, g, "mujoco").captured.reshape(len(dirs), len(steps))
    # Index of the first miss on each ray (a ray captured out to SCAN_MAX ends there).
    first = np.where(ok.all(axis=1), len(steps), np.argmin(ok, axis=1))
    lo = np.where(first > 0, steps[np.maximum(first - 1, 0)], 0.0)
    hi = np.where(first < len(steps), steps[np.minimum(first, len(steps) - 1)], SCAN_MAX)
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        ok = K.close_fingers(mid[:, None] * dirs * SCALE_IN, g, "mujoco").captured
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(first < len(steps), lo, SCAN_MAX)


#: Tables shipped with the package: the geometries of the shipped studies and tests,
#: measured with the MuJoCo version in their key (``benchmarks/capture_tables.py``
#: writes them), so a first run of those studies builds none.
SHIPPED_DIR = Path(__file__).resolve().parent / "capture_tables"


def cache_dir() -> Path:
    """Folder of the tables on disk: ``$XDG_CACHE_HOME/asal_batch/capture``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "asal_batch" / "capture"


def _cache_key(g: K.CaptureGeometry) -> str:
    spec = {"version": TABLE_VERSION, "grid": [N_THETA, N_PSI, SCAN_STEP, SCAN_MAX, BISECTIONS],
            "geometry": dataclasses.asdict(g), "model": K.capture_xml(g), "mujoco": mujoco.__version__}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]


@functools.lru_cache(maxsize=32)
def boundary_table(g: K.CaptureGeometry = K.CaptureGeometry()) -> np.ndarray:
    """Boundary radius (N_THETA, N_PSI) of the physics' capture zone, scaled units.

    Measured with the C engine (the reference contact model) and cached per
    geometry in memory and on disk; a cache that cannot be written is skipped.
    The tables shipped in :data:`SHIPPED_DIR` are read first.
    """
    key = _cache_key(g)
    path = cache_dir() / f"{key}.npy"
    for known in (SHIPPED_DIR / f"{key}.npy", path):
        try:
            return np.load(known)
        except (OSError, ValueError):
            pass
    dirs = ray_directions().reshape(-1, 3)
    radius = _first_miss(g, dirs).reshape(N_THETA, N_PSI).astype(np.float32)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, radius)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the whole table or none
    except OSError:
        pass
    return radius


def capture_margin(radius, rel):
    """Normalised capture margin of each finger pair (JAX, batched over leading axes).

    Args:
        radius: (N_THETA, N_PSI) boundary table (:func:`boundary_table`).
        rel: (..., 3) receptacle (groove) offset from the finger pair's nominal
            grasp in the tool frame [m].

    Returns:
        (...,) ``1 - |s| / r(s_hat)``: 1 at the nominal grasp, 0 on the boundary of
        the capture zone, negative outside (``s`` the offset scaled by :data:`SCALE_IN`).
    """
    s = rel / (jnp.asarray(SCALE_IN, rel.dtype) * C.INCH)
    n = jnp.linalg.norm(s, axis=-1)
    safe = jnp.maximum(n, 1e-9)
    th = jnp.arccos(jnp.clip(s[..., 0] / safe, -1.0, 1.0)) / np.pi * (N_THETA - 1)
    ps = jnp.arctan2(jnp.abs(s[..., 2]), jnp.abs(s[..., 1]) + 1e-12) / (np.pi / 2) * (N_PSI - 1)
    i0 = jnp.clip(jnp.floor(th).astype(jnp.int32), 0, N_THETA - 2)
    j0 = jnp.clip(jnp.floor(ps).astype(jnp.int32), 0, N_PSI - 2)
    ft, fp = th - i0, ps - j0
    r = ((1 - ft) * (1 - fp) * radius[i0, j0] + ft * (1 - fp) * radius[i0 + 1, j0]
         + (1 - ft) * fp * radius[i0, j0 + 1] + ft * fp * radius[i0 + 1, j0 + 1])
    return 1.0 - n / r


def axis_excess(radius, rel):
    """|offset| per tool axis over the zone's half-width on that axis and side (JAX).

    Args:
        radius: (N_THETA, N_PSI) boundary table.
        rel: (..., 3) offsets [m].

    Returns:
        (..., 3): above 1 on an axis whose half-width alone the offset exceeds; the
        largest names the axis a miss was furthest out along.
    """
    mid = (N_THETA - 1) // 2
    x = jnp.where(rel[..., 0] >= 0, radius[0, 0], radius[-1, 0])
    r = jnp.stack([x, jnp.broadcast_to(radius[mid, 0], x.shape), jnp.broadcast_to(radius[mid, -1], x.shape)], -1)
    return jnp.abs(rel) / (r * jnp.asarray(SCALE_IN, rel.dtype) * C.INCH)


def axis_half_widths(radius) -> np.ndarray:
    """Half-widths (3, 2) [in] of the tabulated zone along X, Y, Z (columns +, -)."""
    radius = np.asarray(radius)
    x_pos, x_neg = radius[0, 0], radius[-1, 0]
    y, z = radius[(N_THETA - 1) // 2, 0], radius[(N_THETA - 1) // 2, -1]
    return np.array([[x_pos, x_neg], [y, y], [z, z]]) * SCALE_IN[:, None]
