"""Bloom probes: how far the CCD's bloom moves the dots' centroids, and its common moves.

The statistical model's ``dot_bloom_common_*`` terms are measured here, not
fitted: :func:`bloom_centroid_shifts` renders poses of a grid cell at set
brightest-dot exposures and exposes each image with and without the CCD
model's bloom; :func:`bloom_scale_changes` and :func:`bloom_common_modes`
summarise the moves the dots share.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.truss.script import load_plan
from asal_batch.vision import ccd
from asal_batch.vision import pipeline as P
from asal_batch.vision.validation.grid import DEFAULT_INSTALL, build_grid, perturbed_pose, pose_perturbation
from asal_batch.vision.validation.shooter import InstallShooter

#: Farthest a blob's centroid may lie from a dot's projection to be that dot
#: in :func:`bloom_centroid_shifts` [px]: a dot image is 9 px (6 mm lens,
#: 12 in) to 37 px (12 mm, 5.75 in) across (9-10 px radius measured at
#: 10.5 in on the 12 mm lens, scaled by focal length / range).
_DOT_MATCH_PX = 3.0


def bloom_centroid_shifts(exposures: Sequence[float], lens: str = C.DEFAULT_LENS, range_in: float = 10.5,
                          poses: int = 20, seed: int = 1, plan=None, install: int = DEFAULT_INSTALL,
                          shooter: InstallShooter | None = None):
    """How far the CCD's bloom moves each dot's centroid, per camera side, at a set brightest-dot exposure.

    The poses are those of the full grid's variable-light, perfect-target
    cell at ``(lens, range_in)`` (with ``seed`` 1, the shipped table's). For
    each pose, side and exposure ``E`` the housing intensity is set so that
    the model's brightest dot has exposure ``E`` (a dot's radiance is the
    housing's times the intensity plus the room light's,
    :func:`~asal_batch.sensing.dot_log_exposures`), the camera is
    rendered, and the image is exposed twice with the same CCD noise: with
    the CCD model's bloom and without it (``bloom_px_per_fullwell`` 0). The
    pipeline's blobs of both are matched to the dots' projections; a dot's
    shift is its centroid with bloom less without. Where the blooming
    outliers start
    (:func:`~asal_batch.vision.validation.acceptance.outlier_onset_table`),
    these shifts say which dots moved and how.

    Args:
        exposures: Brightest-dot exposures to set (model units, 1 = a dot
            facing the camera on its axis at the VAP range at intensity 1).
        lens: Lens key.
        range_in: Range of the cell [in] (one of the grid's).
        poses: Poses (the cell's first images).
        seed: Seed of the grid's draws.
        plan: Assembly plan (the default plan if None).
        install: Install number.
        shooter: A renderer of that install and lens to reuse (made if None).

    Returns:
        DataFrame, one row per matched dot: ``side``, ``exposure``, ``pose``,
        ``dot``, ``dot_exposure`` (the model's exposure of that dot),
        ``intensity``, ``x_px``, ``y_px`` (the dot centre's projection),
        ``dx_px``, ``dy_px`` (its move along image x and y, y along the CCD
        columns). :func:`bloom_scale_changes` reads the pattern's scale
        change from them.

    Raises:
        ValueError: For no such cell, a non-positive exposure or ``poses`` < 1.
    """
    exposures = [float(e) for e in exposures]
    if not exposures or not all(math.isfinite(e) and e > 0.0 for e in exposures):
        raise ValueError(f"exposures must be positive numbers, got {exposures!r}")
    if int(poses) < 1:
        raise ValueError(f"poses must be >= 1, got {poses!r}")
    ci, cell = _probe_cell(lens, range_in)
    if shooter is None:
        if plan is None:
            plan = load_plan()
        shooter = InstallShooter(plan, install, lens)
    intr = N.intrinsics(lens)
    nominal = shooter.tool_pose(cell.range_in)
    rows = []
    for k in range(int(poses)):
        rng = np.random.default_rng([int(seed), int(ci), int(k)])
        shooter.set_pose(perturbed_pose(nominal, *pose_perturbation(rng)))
        for side in shooter.sides:
            rows += _side_shifts(shooter, side, exposures, intr, [int(seed), int(ci), k, 7], pose=k)
    return pd.DataFrame(rows, columns=["side", "exposure", "pose", "dot", "dot_exposure", "intensity", "x_px",
                                       "y_px", "dx_px", "dy_px"])


def _probe_cell(lens: str, range_in: float):
    """The full grid's variable-light, perfect-target cell at ``(lens, range_in)``, with its index.

    Raises:
        ValueError: For no such cell.
    """
    grid = build_grid("full")
    found = [(i, c) for i, c in enumerate(grid) if c.lens == lens and c.range_in == float(range_in)
             and c.lighting == "variable" and c.dot_sigma_in == 0.0 and c.mask_sigma_in == 0.0]
    if not found:
        ranges = sorted({c.range_in for c in grid})
        raise ValueError(f"no variable-light perfect-target cell for lens {lens!r} at {range_in!r} in "
                         f"(ranges: {ranges})")
    return found[0]


def _side_shifts(shooter: InstallShooter, side: str, exposures: list[float], intr, ccd_seed: list[int],
                 pose: int) -> list[dict]:
    """The dots' bloom shifts of one camera side at the shooter's pose, per exposure (rows of the probe).

    ``ccd_seed`` seeds the CCD noise of both exposures of an image (with and
    without bloom), so that their centroids differ by the bloom alone.
    """
    with_bloom = ccd.CCDParams()
    without = dataclasses.replace(with_bloom, bloom_px_per_fullwell=0.0)
    shooter.set_fabrication(side)
    pos, rot = shooter.camera(side)
    fr = shooter.target_frame(side)
    p_c, u_c, v_c = (jnp.asarray((fr["centre"] - pos) @ rot), jnp.asarray(fr["u"] @ rot),
                     jnp.asarray(fr["v"] @ rot))
    # Exposure is linear in the intensity: housing * I + room.
    e1 = np.exp(np.asarray(N.dot_log_exposures(p_c, u_c, v_c, 1.0)[0], float))
    e0 = np.exp(np.asarray(N.dot_log_exposures(p_c, u_c, v_c, 0.0)[0], float))
    j = int(np.argmax(e1))
    px = np.asarray(N.project((fr["dots"] - pos) @ rot, intr), float)
    rows = []
    for e in exposures:
        intensity = (e - e0[j]) / (e1[j] - e0[j])
        if intensity < 0.0:
            continue  # the room light alone is brighter
        shooter.set_intensity(intensity)
        rad = shooter.radiance(side)
        cents = []
        for params in (with_bloom, without):
            img = ccd.expose(rad, params, rng=np.random.default_rng(ccd_seed))
            blobs, _ = P.find_blobs(img)
            cents.append(np.array([b.centroid for b in blobs], float).reshape(-1, 2))
        for d in range(len(px)):
            near = [c[np.argmin(np.linalg.norm(c - px[d], axis=1))] if len(c) else None for c in cents]
            if any(c is None or np.linalg.norm(c - px[d]) > _DOT_MATCH_PX for c in near):
                continue
            rows.append({"side": side, "exposure": e, "pose": pose, "dot": d,
                         "dot_exposure": float(intensity * (e1[d] - e0[d]) + e0[d]),
                         "intensity": float(intensity), "x_px": float(px[d][0]), "y_px": float(px[d][1]),
                         "dx_px": float(near[0][0] - near[1][0]),
                         "dy_px": float(near[0][1] - near[1][1])})
    return rows


#: Brightest-dot exposures of the bloom probe that measured the model's
#: common-move defaults (:func:`bloom_common_modes`), and the two bands they
#: are summarised over: the CCD's first bloom level, and from its second on.
BLOOM_PROBE_EXPOSURES = (0.97, 0.98, 0.99, 1.0, 1.02, 1.04, 1.07, 1.1, 1.15, 1.2)
BLOOM_FIRST_BAND = (0.975, 1.05)
BLOOM_SECOND_BAND = (1.05, math.inf)


def bloom_common_modes(shifts) -> dict[str, float]:
    """The bloom's common dot moves, summarised as the statistical model's ``dot_bloom_common_*`` terms.

    From :func:`bloom_centroid_shifts` output (several cells may be
    concatenated): per image (side, exposure, pose and, where present, lens
    and range) the common radial move (:func:`bloom_scale_changes`' scale
    times the dots' RMS image radius) and the mean move along x and y; their
    RMS over the images whose brightest-dot exposure lies in
    :data:`BLOOM_FIRST_BAND`, and the ratio of the RMS in
    :data:`BLOOM_SECOND_BAND` to it. The shipped defaults come from
    ``bloom_common_modes(pd.concat([bloom_centroid_shifts(BLOOM_PROBE_EXPOSURES,
    lens, r, poses=12).assign(lens=lens, range_in=r) for lens in ("12mm",
    "6mm") for r in (12.0, 9.0)]))``, the fit ranges.

    Args:
        shifts: :func:`bloom_centroid_shifts` rows.

    Returns:
        ``radial_px``, ``x_px``, ``y_px`` (first band),
        ``second_gain_radial``, ``second_gain_x``, ``second_gain_y`` and
        ``n_first``, ``n_second`` (images per band).

    Raises:
        ValueError: If no image falls in the first band.
    """
    sc = bloom_scale_changes(shifts)
    sc["radial_px"] = sc["scale"] * sc["radius_px"]

    def rms(band):
        b = sc[(sc["exposure"] >= band[0]) & (sc["exposure"] < band[1])]
        return len(b), {ax: float(np.sqrt(np.mean(np.square(b[col])))) if len(b) else math.nan
                        for ax, col in (("radial", "radial_px"), ("x", "dx_px"), ("y", "dy_px"))}

    n1, first = rms(BLOOM_FIRST_BAND)
    if n1 == 0:
        raise ValueError(f"no probe image at a brightest-dot exposure in {BLOOM_FIRST_BAND}")
    n2, second = rms(BLOOM_SECOND_BAND)
    out = {f"{ax}_px": first[ax] for ax in ("radial", "x", "y")}
    out.update({f"second_gain_{ax}": second[ax] / first[ax] for ax in ("radial", "x", "y")})
    out.update(n_first=float(n1), n_second=float(n2))
    return out


def bloom_scale_changes(shifts):
    """The common part of the bloom's dot moves: the pattern's change of image scale, per image.

    A move shared by all dots away from (or towards) the pattern's centre
    changes the pattern's apparent size, which the planar pose reads as range:
    a relative scale change ``s`` is a range error of about ``-s`` times the
    range. Independent centroid noise hardly changes the scale (its part
    averages over the dots); the bloom of dots lit alike moves them together.

    Args:
        shifts: :func:`bloom_centroid_shifts` output.

    Returns:
        DataFrame, one row per image (side, exposure, pose, and lens and
        range where ``shifts`` has those columns) whose five dots were all
        matched: ``scale`` (the least-squares common scale change of the
        dots' moves about their mean position, ``sum(d . r) / sum(r . r)``,
        ``r`` a dot's position less the dots' mean), ``radius_px`` (the RMS
        of ``r``), ``dx_px`` and ``dy_px`` (the mean move) and ``rms_px``
        (the RMS move).

    Raises:
        ValueError: If ``shifts`` lacks the dots' positions (``x_px``, ``y_px``).
    """
    need = {"side", "exposure", "pose", "x_px", "y_px", "dx_px", "dy_px"}
    missing = sorted(need - set(shifts.columns))
    if missing:
        raise ValueError(f"shifts lacks columns {missing} (from bloom_centroid_shifts)")
    n_dots = len(C.TARGET_DOTS_IN)
    keys = [k for k in ("lens", "range_in") if k in shifts.columns] + ["side", "exposure", "pose"]
    rows = []
    for key, g in shifts.groupby(keys, sort=True):
        if len(g) != n_dots:
            continue  # a dot unmatched: its move is unknown
        pos = g[["x_px", "y_px"]].to_numpy(float)
        mv = g[["dx_px", "dy_px"]].to_numpy(float)
        r = pos - pos.mean(axis=0)
        rows.append(dict(zip(keys, key)) | {
            "scale": float(np.sum(mv * r) / np.sum(r * r)),
            "radius_px": float(np.sqrt(np.mean(np.sum(r * r, axis=1)))),
            "dx_px": float(mv[:, 0].mean()), "dy_px": float(mv[:, 1].mean()),
            "rms_px": float(np.sqrt(np.mean(np.sum(mv * mv, axis=1))))})
    return pd.DataFrame(rows, columns=keys + ["scale", "radius_px", "dx_px", "dy_px", "rms_px"])

