"""Calibration tables drawn from the statistical camera model itself (tests, and a check of the likelihood).

:func:`synthetic_table` gives a table with the columns of a rendered one
(:data:`asal_batch.vision.validation.likelihood.REQUIRED_COLUMNS`), its
errors and detections drawn by :func:`asal_batch.sensing.observe` with known
parameters, so a calibration on it can be checked against them.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.vision.validation.likelihood import N_DOTS


def synthetic_table(params: N.NoiseModelParams, ranges_in: Sequence[float], intensities: Sequence[float],
                    dot_sigmas_in: Sequence[float], n_per_cell: int, seed: int = 0, lens: str = "12mm",
                    pose_sigma_in: float = 0.3, tilt_sigma_deg: float = 5.0):
    """A calibration table drawn from the statistical model itself.

    Each cell (range x intensity x dot sigma) holds ``n_per_cell`` images of a
    target roughly facing a camera at the origin, with a random offset and
    tilt, random per-dot offsets of the cell's sigma, observed by
    :func:`~asal_batch.sensing.observe` with ``fab_shape``. The same
    columns as a rendered table, so the calibration cannot tell them apart.

    Args:
        params: The "true" parameters.
        ranges_in: Target ranges [in].
        intensities: Light intensities.
        dot_sigmas_in: Per-dot offset sigmas [in].
        n_per_cell: Images per cell.
        seed: Seed of all draws.
        lens: Lens key.
        pose_sigma_in: Lateral target offset sigma [in].
        tilt_sigma_deg: Target tilt sigma [deg].

    Returns:
        DataFrame with :data:`~asal_batch.vision.validation.likelihood.REQUIRED_COLUMNS` plus ``status``, the cell
        factors ``range_in``, ``dot_sigma_in``, and ``cell`` (its name) and
        ``side`` (``"l"``), the spread stage's groups.
    """
    rng = np.random.default_rng(seed)
    intr = N.intrinsics(lens)
    cells = np.array([(r, i, d) for r in ranges_in for i in intensities for d in dot_sigmas_in], float)
    cell = np.repeat(np.arange(len(cells)), n_per_cell)
    r_in, inten, dsig = cells[cell, 0], cells[cell, 1], cells[cell, 2]
    n = len(cell)
    centre = np.stack([rng.normal(0, pose_sigma_in, n), rng.normal(0, pose_sigma_in, n), r_in], axis=1) * C.INCH
    tilt = np.radians(rng.normal(0, tilt_sigma_deg, (n, 2)))
    normal = np.stack([np.sin(tilt[:, 0]), np.sin(tilt[:, 1]), -np.ones(n)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    u = np.array([1.0, 0.0, 0.0]) - normal[:, :1] * normal  # u in the plane, near +x
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    offs = rng.normal(0.0, 1.0, (n, N_DOTS, 2)) * (dsig * C.INCH)[:, None, None]
    fb, fs = N.fabrication_terms(jnp.asarray(offs, jnp.float32))
    tv = N.TargetView(jnp.asarray(centre, jnp.float32), jnp.asarray(u, jnp.float32),
                      jnp.asarray(v, jnp.float32), jnp.asarray(normal, jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(seed), n)

    def observe(key, target, intensity, fab_bias, fab_shape, dots):
        # The per-dot offsets reach the dot-level model too (dot_model = 1).
        return N.observe(params, key, jnp.zeros(3), jnp.eye(3), target, intensity, intr, fab_bias, 0.0,
                         fab_shape, dot_offsets=dots)

    obs = jax.jit(jax.vmap(observe))(keys, tv, jnp.asarray(inten, jnp.float32), fb, fs,
                                     jnp.asarray(offs, jnp.float32))
    names = np.array([f"r{r:05.2f} i{i:.2f} dot{d:.3f}" for r, i, d in cells])
    return _table(obs, names[cell], r_in, dsig, inten, lens, centre, u, v, normal, offs)


def _table(obs, cell_names, r_in, dsig, inten, lens: str, centre, u, v, normal, offs):
    """The table's columns from the model's observations and the drawn targets (one row per image)."""
    det = np.asarray(obs.detected)
    pos = np.asarray(obs.position, np.float64)
    bled = np.asarray(obs.bled)
    lit = np.asarray(obs.lit)
    n = len(cell_names)
    cols = {"cell": cell_names, "side": ["l"] * n,
            "range_in": r_in, "dot_sigma_in": dsig, "intensity": inten, "lens": [lens] * n,
            "true_x_m": centre[:, 0], "true_y_m": centre[:, 1], "true_z_m": centre[:, 2],
            "detected": det, "shadow_scale": np.zeros(n),
            "status": np.where(det, "ok", np.where(bled, "bled", np.where(~lit, "no_target", "too_few_dots"))),
            "mask_du_m": np.zeros(n), "mask_dv_m": np.zeros(n)}
    for a, vec in (("u", u), ("v", v), ("n", normal)):
        for j, ax in enumerate("xyz"):
            cols[f"{a}_cam_{ax}"] = vec[:, j]
    for j, ax in enumerate("xyz"):
        cols[f"est_{ax}_m"] = np.where(det, pos[:, j], np.nan)
    for j in range(N_DOTS):
        cols[f"dot{j}_du_m"], cols[f"dot{j}_dv_m"] = offs[:, j, 0], offs[:, j, 1]
    return pd.DataFrame(cols)
