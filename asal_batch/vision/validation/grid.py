"""The validation grid: its cells, presets and the per-image camera-pose draws.

Over a grid of cells -- range (12 in down to pose E, 5.75 in; paper §7),
lighting (fixed intensities and the variable schedule, §7), target
fabrication (dot-location errors and mask shift, §3, §7), lens (12 mm, 6 mm;
§3) -- images of install 5 are rendered from randomly perturbed camera poses
(:mod:`asal_batch.vision.validation.shooter`). A *fit* part of the grid
calibrates the statistical model; the *held-out* part (alternate ranges)
checks it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N

#: Install rendered: 5 (B1-T0), a two-receptacle install whose left camera
#: also sees a second target of its node (the paper's §7 multiple-target
#: case, so identification is exercised) and whose right camera sees its own.
DEFAULT_INSTALL = 5
#: Camera pose perturbation per image. choice: the tool frame is moved by
#: N(0, 0.2 in) per axis and turned by N(0, 0.5 deg) about each axis -- the
#: size of the robot's and the approach's small errors -- so a cell's images
#: are not copies of one view.
POSE_SIGMA_IN = 0.2
POSE_ROT_SIGMA_DEG = 0.5
#: Baseline fabrication of the lighting block: EpisodeConfig's default dot
#: sigma, rolled-back mask (paper §7 fix: no shift).
BASELINE_FAB = (0.01, 0.0)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of the validation grid (both camera sides are rendered in it).

    Attributes:
        range_in: Nominal tool range from the goal [in] (12 = VAP, 5.75 = pose E).
        lighting: ``"fixed"`` or ``"variable"`` (paper §7).
        level: Fixed light intensity (1.0 suits 12 in); ignored for variable.
        dot_sigma_in: Per-dot location error sigma, per axis [in].
        mask_sigma_in: Mask shift sigma, per axis [in] (laminated mask, §7).
        lens: ``"12mm"`` or ``"6mm"``.
        split: ``"fit"`` (calibration data) or ``"held_out"`` (acceptance).
    """

    range_in: float
    lighting: str
    level: float
    dot_sigma_in: float
    mask_sigma_in: float
    lens: str
    split: str = "fit"

    @property
    def intensity(self) -> float:
        """Light intensity of the cell's images (the variable schedule at its range)."""
        if self.lighting == "variable":
            return float(N.variable_intensity(self.range_in * C.INCH))
        return float(self.level)

    @property
    def light_label(self) -> str:
        """``"variable"`` or ``"fixed 1.00"``."""
        return "variable" if self.lighting == "variable" else f"fixed {self.level:.2f}"

    @property
    def name(self) -> str:
        """Unique, readable label."""
        return (f"{self.lens} r{self.range_in:05.2f} {self.light_label.replace(' ', '')} "
                f"dot{self.dot_sigma_in:.3f} mask{self.mask_sigma_in:.3f}")


#: Grid presets: ranges, held-out ranges, fixed levels of the lighting block,
#: fabrication levels of the fabrication block (variable light), lenses,
#: images per cell, and (optionally) images per held-out cell. choice for the
#: full grid: 72 and 480 poses. The held-out cells are where the criteria are
#: judged (spread to 20 %, detection to 0.05), and they must be decided by
#: the model, not by sampling: at 120 poses a pipeline that *was* the
#: calibrated model would still fail 2.5 of the 191 held-out checks on
#: average (no failure in 5 % of draws;
#: :func:`asal_batch.vision.validation.acceptance.exact_model_misses`), the
#: over-exposed cells' errors being heavy-tailed and a detection rate near
#: 0.5 having a sampling std of 0.046. At 480 that expectation is 0.32 (no
#: failure in 74 %), so a failed check points at the model. The price is
#: render time: the 120-pose grid took 2011 s on two workers, the 360 more
#: poses per held-out cell another 57 min (other jobs sharing the two cores).
#: ``fit_fixed_levels``: more fixed levels on the fit ranges only, appended
#: after the other cells (so the draws of those keep their cell indices).
#: choice for the full grid: 0.8, 1.2 and 1.45, where the fit ranges' images
#: bleed part of the time (the closest pair's model exposure near 1.1-1.4),
#: so that the fit sees each lens's and camera's bleeding transition: with
#: the levels 0.25, 1 and 2 alone, the fit ranges hold no transition of the
#: 6 mm lens's right camera, and the held-out one at 10.5 in (fixed 1.0)
#: was missed by 0.12.
GRIDS = {
    "full": {"ranges": (12.0, 10.5, 9.0, 7.5, 5.75), "held_out": (10.5, 7.5),
             "fixed_levels": (0.25, 1.0, 2.0), "fab_levels": ((0.0, 0.0), (0.03, 0.0), (0.01, 0.03)),
             "lenses": ("12mm", "6mm"), "images": 72, "held_out_images": 480,
             "fit_fixed_levels": (0.8, 1.2, 1.45)},
    "quick": {"ranges": (12.0, 9.5, 7.0, 5.75), "held_out": (9.5,), "fixed_levels": (1.0,),
              "fab_levels": ((0.03, 0.0),), "lenses": ("12mm",), "images": 5},
    "tiny": {"ranges": (12.0, 9.0, 7.0), "held_out": (9.0,), "fixed_levels": (),
             "fab_levels": (), "lenses": ("12mm",), "images": 3},
}


def build_grid(preset: str = "full") -> list[Cell]:
    """Cells of a grid preset (:data:`GRIDS`).

    Two blocks share the variable-light, baseline-fabrication cells: the
    lighting block (fixed levels and the variable schedule, baseline
    fabrication) and the fabrication block (variable light, each fabrication
    level). Every cell is crossed with the ranges and lenses; ranges in
    ``held_out`` form the held-out part. Then, on the fit ranges only, the
    lighting block's extra levels ``fit_fixed_levels`` (after all other
    cells, so that those keep their indices and draws).

    Args:
        preset: ``"full"``, ``"quick"`` or ``"tiny"``.

    Returns:
        The list of :class:`Cell`.
    """
    g = GRIDS[preset]
    cells = []
    for lens in g["lenses"]:
        for r in g["ranges"]:
            split = "held_out" if r in g["held_out"] else "fit"
            lights = [("fixed", lv) for lv in g["fixed_levels"]] + [("variable", 1.0)]
            for mode, lv in lights:
                cells.append(Cell(r, mode, lv, *BASELINE_FAB, lens, split))
            for dot, mask in g["fab_levels"]:
                cells.append(Cell(r, "variable", 1.0, dot, mask, lens, split))
    for lens in g["lenses"]:
        for r in g["ranges"]:
            if r not in g["held_out"]:
                for lv in g.get("fit_fixed_levels", ()):
                    cells.append(Cell(r, "fixed", lv, *BASELINE_FAB, lens, "fit"))
    return cells



def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix of small angles about x, y, z [rad] (applied z y x)."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def pose_perturbation(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An image's camera pose perturbation: the first draws of its generator.

    Args:
        rng: The image's generator (seeded by (seed, cell index, image)).

    Returns:
        ``(d_pos, d_rot)``: position offset [m] and small angles [rad] of the
        tool frame (:data:`POSE_SIGMA_IN`, :data:`POSE_ROT_SIGMA_DEG`).
    """
    return rng.normal(0.0, POSE_SIGMA_IN * C.INCH, 3), np.radians(rng.normal(0.0, POSE_ROT_SIGMA_DEG, 3))


def perturbed_pose(nominal: np.ndarray, d_pos: np.ndarray, d_rot: np.ndarray) -> np.ndarray:
    """The nominal tool pose (4x4) moved and turned by a perturbation, in its own frame."""
    pose = nominal.copy()
    pose[:3, :3] = nominal[:3, :3] @ _rotation(*d_rot)
    pose[:3, 3] = nominal[:3, 3] + nominal[:3, :3] @ d_pos
    return pose
