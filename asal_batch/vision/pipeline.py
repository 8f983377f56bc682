"""Pose pipeline of the ASAL vision system, on real (rendered + CCD) images.

From one 8-bit grey image to the target's pose, as the 1996 image-processing
computer did it (paper §1.2, §3, §7), with OpenCV:

1. threshold (Otsu, floored at a minimum level so that a dark, noisy frame
   gives no blobs), connected components, intensity-weighted centroids;
2. reject blobs by area and shape (area, aspect of the second moments,
   solidity): bled (merged) dots fail the shape test;
3. identify the keyed five-dot pattern (:data:`asal_batch.constants.TARGET_DOTS_IN`):
   four corner dots on the convex hull, the key dot inside near one corner;
   the key names the corners, and the direction of the target's u axis in the
   image tells a receptacle pointing the other way (the pattern turned 180 deg,
   as on the opposite side of a node) from the expected one;
4. when several patterns pass, the paper's rule (§7): match each to the
   expected targets by image position and take the one whose target is
   closest to the end-effector midpoint;
5. pose by ``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE`` (planar target),
   keeping both IPPE solutions: their reprojection errors are often nearly
   equal, the two-fold ambiguity (normal mirrored about the line of sight) that
   makes the angles unreliable (§3, figs. 13-15) while the translation is good.

Failures come back as a status, never as numbers: ``ok``, ``no_target`` (no
dot-like blob), ``too_few_dots`` (blobs but no complete pattern), ``bled``
(no pattern and saturated blobs: over-exposure, §7), ``turned`` (only
patterns turned 180 deg from every expected target were found), ``ambiguous``
(several patterns and neither the database positions nor the rule can
tell which is wanted).

Frames: camera frame with OpenCV axes (x right, y down, z forward), metres;
object frame = target frame (u, v, w = outward normal), origin the target centre.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence

import cv2
import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.vision.projection import project_world

#: Dot centres in the target frame (u, v, 0) [m], in TARGET_DOTS_IN order.
OBJECT_POINTS = np.array([[u, v, 0.0] for u, v in C.TARGET_DOTS_IN]) * C.INCH
#: Index of the key dot and of the corner it sits near, in TARGET_DOTS_IN.
KEY_INDEX = 4
CORNER_INDICES = (0, 1, 2, 3)

STATUSES = ("ok", "no_target", "too_few_dots", "bled", "turned", "ambiguous")


def camera_matrix(lens: str = C.DEFAULT_LENS) -> np.ndarray:
    """Pinhole camera matrix of the ASAL camera (square pixels, centred).

    Args:
        lens: Lens key of :data:`asal_batch.constants.LENS_FOCAL_MM`.

    Returns:
        3x3 matrix with fx = fy = focal_px(lens) and principal point
        ((W-1)/2, (H-1)/2), as MuJoCo renders.
    """
    f = C.focal_px(lens)
    return np.array([[f, 0.0, (C.IMAGE_WIDTH_PX - 1) / 2.0],
                     [0.0, f, (C.IMAGE_HEIGHT_PX - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class PipelineParams:
    """Parameters of the image pipeline (all choices, with the reason).

    Attributes:
        min_threshold: Lowest grey level a dot may be thresholded at [DN].
            choice: 40; Otsu on a dark frame splits the noise, the floor keeps a
            frame with no lit target from producing blobs (read noise ~1 DN).
        otsu: Use Otsu's threshold (else ``min_threshold`` alone). choice: True,
            it follows the light level from 12 in to 5.75 in.
        min_area_px: Smallest accepted blob [px]. choice: 12 px; the dot is
            ~9 px across at 12 in with the 6 mm lens (~64 px area), noise
            specks and glints are smaller.
        max_area_px: Largest accepted blob [px]. choice: 5000 px; a dot at
            5.75 in with the 12 mm lens is ~1100 px, blooming may double it.
        min_aspect: Smallest minor/major axis ratio of a blob's second
            moments. choice: 0.35; a disc seen 60 deg off its normal (the
            noise model's viewing limit) gives 0.5.
        min_solidity: Smallest blob area / convex hull area. choice: 0.85; a
            disc is ~0.95 in pixels, two dots bled together (a peanut) less.
        saturation_level: Grey level counted as saturated [DN]. choice: 254.
        bled_saturated_px: Saturated pixels a blob needs to count as
            over-exposed. choice: 5.
        key_tolerance: Largest distance of the key dot from its model position,
            after mapping the four corners onto the model corners by a
            homography, relative to the pattern's short side. choice: 0.15
            (0.15 in), far above centroid noise, far below the 0.49 in to the
            nearest wrong position.
        size_ratio_max: Largest ratio of the biggest to the smallest dot area
            in a pattern. choice: 3; the five dots are equal, perspective at 60
            deg and blooming change them by less.
        max_blobs: Most accepted blobs the 5-subset search runs on (brightest
            by area kept). choice: 16 (4368 subsets).
        ambiguity_ratio: Second IPPE solution's reprojection error over the
            first's below which the angles are flagged ambiguous. choice: 2.
        max_reproj_px: Largest RMS reprojection error of the best planar pose
            for five points to count as one target [px]. choice: 1.5 px; real
            patterns fit to < 0.1 px (clean) and ~0.05 px with CCD noise, five
            dots drawn from two targets or stray glints miss by tens of pixels.
        match_margin: When several patterns match the same expected target,
            the nearest one (to its expected image position) is taken only if
            the next is at least this many times farther. choice: 2.
        max_roll_deg: Largest angle between a pattern's u axis in the image
            and an expected target's for the two to match [deg]. choice: 25;
            deflections and the +/-3 deg roll search (§7) turn a target by a
            few degrees, the other receptacles of a node sit 60 deg or more
            apart.
        dot_size_range: Allowed ratio of a dot's equivalent diameter to the
            one the pattern's size predicts (0.25 in per 1.4 in of u side).
            choice: (0.5, 2.5); perspective and thresholding shrink a dot,
            blooming grows it.
        centroid_window_px: How the centroid of a blob is weighted. 0: by the
            grey level above the threshold, over the blob's pixels. ``k > 0``:
            by the grey level itself, over the blob grown by ``k`` pixels
            (a square ``2k+1`` dilation), which is linear in each edge pixel's
            coverage; weighting above a high threshold is not, and it pulls
            the centroid toward the pixel grid (on the 12 mm left camera at
            7.5 in, where the node's lit struts lift Otsu's threshold to ~90
            DN, a window of 2 px cuts the pose spread 2.5x in y and z). Other
            blobs within the window count in it. choice: 2 (the shipped
            calibration is rendered with it).
    """

    min_threshold: float = 40.0
    otsu: bool = True
    min_area_px: int = 12
    max_area_px: int = 5000
    min_aspect: float = 0.35
    min_solidity: float = 0.85
    saturation_level: int = 254
    bled_saturated_px: int = 5
    key_tolerance: float = 0.15
    size_ratio_max: float = 3.0
    max_blobs: int = 16
    ambiguity_ratio: float = 2.0
    max_reproj_px: float = 1.5
    match_margin: float = 2.0
    max_roll_deg: float = 25.0
    dot_size_range: tuple[float, float] = C.PIPELINE_DOT_SIZE_RANGE
    centroid_window_px: int = 2


@dataclasses.dataclass(frozen=True)
class ExpectedTarget:
    """What the assembly database says about a candidate target in this image.

    Attributes:
        centre_px: Expected image position of the target centre (2,) [px].
        u_dir_px: Expected image direction of the target's u axis (2,), or
            None to accept either orientation.
        midpoint_distance: Distance of the target from the end-effector
            midpoint [m] (the paper's selection rule).
        name: Label for reports.
    """

    centre_px: np.ndarray
    u_dir_px: np.ndarray | None = None
    midpoint_distance: float = 0.0
    name: str = ""

    @classmethod
    def from_dots(cls, dots_px: np.ndarray, midpoint_distance: float = 0.0, name: str = "") -> ExpectedTarget:
        """Expectation from the projected dots of a database target (5, 2) [px].

        Args:
            dots_px: Expected image positions of the dots in TARGET_DOTS_IN order.
            midpoint_distance: Target distance from the end-effector midpoint [m].
            name: Label.

        Returns:
            The expectation (centre = mean of the four corners, u from them).
        """
        d = np.asarray(dots_px, dtype=float)
        return cls(centre_px=_pattern_centre(d), u_dir_px=_u_direction(d),
                   midpoint_distance=float(midpoint_distance), name=name)


@dataclasses.dataclass
class Blob:
    """One connected bright region.

    Attributes:
        centroid: Intensity-weighted centroid (x, y) [px].
        area: Pixel count.
        aspect: Minor/major axis ratio of its second moments.
        solidity: Area / convex hull area.
        saturated_px: Pixels at or above the saturation level.
        accepted: Passed the area and shape tests and does not touch the image border.
        reason: Why it was rejected ("" if accepted).
    """

    centroid: np.ndarray
    area: int
    aspect: float
    solidity: float
    saturated_px: int
    accepted: bool
    reason: str = ""


@dataclasses.dataclass
class Pattern:
    """A five-dot group that passed identification.

    Attributes:
        blob_indices: Indices into the accepted blobs, in TARGET_DOTS_IN order.
        dots_px: Dot image points (5, 2) [px], in TARGET_DOTS_IN order.
        centre_px: Image position of the target centre [px].
        u_dir_px: Image direction of the target u axis (unit 2-vector).
        key_error: Key-dot misfit relative to the short side (see params).
        turned: Matched no expected target, and its u axis points against
            the nearest one's: a receptacle pointing the other way.
        expected_index: Index of the matched expected target, -1 if none.
    """

    blob_indices: tuple[int, ...]
    dots_px: np.ndarray
    centre_px: np.ndarray
    u_dir_px: np.ndarray
    key_error: float
    turned: bool = False
    expected_index: int = -1


@dataclasses.dataclass
class PoseResult:
    """Outcome of the pipeline on one image.

    Everything numeric is None unless ``status == "ok"``.

    Attributes:
        status: One of :data:`STATUSES`.
        message: Human-readable detail.
        dots_px: Dot image points (5, 2) [px], TARGET_DOTS_IN order.
        rvecs: Both IPPE rotation vectors (2, 3) (target frame to camera),
            best reprojection first.
        tvecs: Both IPPE translations (2, 3) [m]: the target centre in the
            camera frame (OpenCV axes).
        reproj_err_px: RMS reprojection error of each solution (2,) [px].
        position: Target centre in the camera frame (3,) [m] (solution 0;
            both solutions agree on it to within noise).
        angles: (roll, pitch, yaw) of each solution (2, 3) [rad], with the
            convention of :func:`asal_batch.sensing.target.target_angles`.
        angles_ambiguous: The two IPPE solutions fit about equally well
            (error ratio below ``ambiguity_ratio``): the angles are unreliable.
        threshold: Grey threshold used [DN].
        blobs: All blobs found (accepted and rejected).
        patterns: All patterns that passed identification.
        chosen: Index of the chosen pattern in ``patterns``, -1 if none.
        saturated: Some blob was saturated.
        lens: Lens the camera matrix was built for.
    """

    status: str
    message: str = ""
    dots_px: np.ndarray | None = None
    rvecs: np.ndarray | None = None
    tvecs: np.ndarray | None = None
    reproj_err_px: np.ndarray | None = None
    position: np.ndarray | None = None
    angles: np.ndarray | None = None
    angles_ambiguous: bool | None = None
    threshold: float = 0.0
    blobs: list[Blob] = dataclasses.field(default_factory=list)
    patterns: list[Pattern] = dataclasses.field(default_factory=list)
    chosen: int = -1
    saturated: bool = False
    lens: str = C.DEFAULT_LENS

    @property
    def ok(self) -> bool:
        """The pose is valid."""
        return self.status == "ok"

    def as_observation(self) -> dict:
        """The fields this result shares with the statistical model's output.

        For comparing rendered-image results with
        :class:`asal_batch.sensing.observe.ImageObservation` (the calibration
        target): ``detected``, ``bled``, ``position`` (camera frame, m; NaN
        when not detected) and ``angles`` (IPPE solution 0, rad; NaN when not
        detected).

        Returns:
            Dict of those four fields.
        """
        nan3 = np.full(3, np.nan)
        return {
            "detected": self.ok,
            "bled": self.status == "bled",
            "position": self.position.copy() if self.ok else nan3,
            "angles": self.angles[0].copy() if self.ok else nan3.copy(),
        }


# ---------------------------------------------------------------------------
# Pattern geometry helpers
# ---------------------------------------------------------------------------
def _pattern_centre(dots: np.ndarray) -> np.ndarray:
    """Image of the target centre: the diagonals' intersection of the corners.

    The diagonals of the corner rectangle cross at the target centre, and
    that crossing survives perspective (the mean of the corners does not).
    """
    p0, p1, p2, p3 = (np.append(dots[i], 1.0) for i in CORNER_INDICES)
    x = np.cross(np.cross(p0, p2), np.cross(p1, p3))
    if abs(x[2]) < 1e-12:
        return dots[list(CORNER_INDICES)].mean(axis=0)
    return x[:2] / x[2]


def _u_direction(dots: np.ndarray) -> np.ndarray:
    """Unit image direction of the target u axis (corners 0->1 and 3->2)."""
    d = (dots[1] - dots[0]) + (dots[2] - dots[3])
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.array([1.0, 0.0])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _model_uv() -> np.ndarray:
    return np.asarray(C.TARGET_DOTS_IN, dtype=float)


def _signed_area(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _key_corner() -> int:
    uv = _model_uv()
    return int(np.argmin(np.linalg.norm(uv[list(CORNER_INDICES)] - uv[KEY_INDEX], axis=1)))


#: Model corners seen from the front in image-like axes (u right, v up = -y):
#: their signed area sets the cyclic order the image hull must follow.
_MODEL_IMAGE_SIGN = np.sign(_signed_area(_model_uv()[list(CORNER_INDICES)] * np.array([1.0, -1.0])))


def identify(points: np.ndarray, areas: np.ndarray, params: PipelineParams) -> Pattern | None:
    """Try to read five image points as the keyed target pattern.

    Args:
        points: (5, 2) candidate dot centroids [px].
        areas: (5,) their areas [px].
        params: Pipeline parameters.

    Returns:
        The :class:`Pattern` (``blob_indices`` local to ``points``), or None.
    """

    if areas.max() > params.size_ratio_max * max(areas.min(), 1):
        return None
    hull = cv2.convexHull(points.astype(np.float32), returnPoints=False).ravel()
    if len(hull) != 4:
        return None
    inner = next(i for i in range(5) if i not in hull)
    ring = [int(i) for i in hull]
    # Cyclic order as the model's when seen from the front (never mirrored:
    # the dots are on the front face).
    if np.sign(_signed_area(points[ring])) != _MODEL_IMAGE_SIGN:
        ring = ring[::-1]
    # The hull corner nearest the key is the model's key corner.
    kc = _key_corner()
    near = int(np.argmin([np.linalg.norm(points[i] - points[inner]) for i in ring]))
    shift = (near - kc) % 4
    ordered = [ring[(k + shift) % 4] for k in range(4)]
    img = np.array([points[i] for i in ordered] + [points[inner]], dtype=np.float64)
    # Check the key against the model through the corners' homography.
    model = _model_uv()
    h = cv2.getPerspectiveTransform(img[:4].astype(np.float32), model[:4].astype(np.float32))
    k = h @ np.append(img[4], 1.0)
    key_uv = k[:2] / k[2]
    short = float(min(np.ptp(model[:4, 0]), np.ptp(model[:4, 1])))
    err = float(np.linalg.norm(key_uv - model[KEY_INDEX])) / short
    if not np.isfinite(err) or err > params.key_tolerance:
        return None
    # Dots must be as big as the pattern's scale says: rejects groups mixing
    # dots of different targets or glints.
    side_px = 0.5 * (np.linalg.norm(img[1] - img[0]) + np.linalg.norm(img[2] - img[3]))
    want = side_px * C.TARGET_DOT_DIAMETER_IN / float(np.ptp(model[:4, 0]))
    diam = np.sqrt(4.0 * areas / np.pi)
    lo, hi = params.dot_size_range
    if want <= 0 or np.any(diam < lo * want) or np.any(diam > hi * want):
        return None
    return Pattern(blob_indices=tuple(ordered) + (inner,), dots_px=img, centre_px=_pattern_centre(img),
                   u_dir_px=_u_direction(img), key_error=err)


# ---------------------------------------------------------------------------
# Image to blobs
# ---------------------------------------------------------------------------
def find_blobs(image: np.ndarray, params: PipelineParams = PipelineParams()) -> tuple[list[Blob], float]:
    """Threshold, label and measure the bright blobs of a grey image.

    Args:
        image: (H, W) uint8 grey image (or (H, W, 3) RGB, converted).
        params: Pipeline parameters.

    Returns:
        ``(blobs, threshold)``.
    """

    grey = _grey(image)
    thr = float(params.min_threshold)
    if params.otsu:
        otsu, _ = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        thr = max(thr, float(otsu))
    mask = (grey > thr).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs = []
    win = int(params.centroid_window_px)
    kernel = np.ones((2 * win + 1, 2 * win + 1), np.uint8) if win > 0 else None
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        x0, y0, bw, bh = (int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                     cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        sub = labels[y0:y0 + bh, x0:x0 + bw] == k
        ys, xs = np.nonzero(sub)
        if win > 0:
            # The blob grown by `win` px, weighted by the grey level itself.
            wx0, wy0 = max(x0 - win, 0), max(y0 - win, 0)
            wx1, wy1 = min(x0 + bw + win, grey.shape[1]), min(y0 + bh + win, grey.shape[0])
            region = cv2.dilate((labels[wy0:wy1, wx0:wx1] == k).astype(np.uint8), kernel).astype(bool)
            wk = grey[wy0:wy1, wx0:wx1][region].astype(np.float64)
        else:
            # The blob itself, weighted by the signal above threshold.
            wx0, wy0, region = x0, y0, sub
            wk = grey[y0:y0 + bh, x0:x0 + bw][sub].astype(np.float64) - thr
        rys, rxs = np.nonzero(region)
        cx = wx0 + float(np.sum(rxs * wk) / wk.sum())
        cy = wy0 + float(np.sum(rys * wk) / wk.sum())
        sat = int(np.sum(grey[y0:y0 + bh, x0:x0 + bw][sub] >= params.saturation_level))
        if area >= 3:
            cov = np.cov(np.stack([xs, ys]).astype(float))
            ev = np.linalg.eigvalsh(cov)
            aspect = float(np.sqrt(max(ev[0], 0.0) / ev[1])) if ev[1] > 0 else 1.0
            cnts, _ = cv2.findContours(sub.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            hull_area = cv2.contourArea(cv2.convexHull(np.vstack(cnts)))
            # Pixel count vs polygon area through pixel centres: add the half-pixel rim.
            perim = cv2.arcLength(cv2.convexHull(np.vstack(cnts)), True)
            solidity = float(area / (hull_area + 0.5 * perim + 1.0)) if hull_area > 0 else 1.0
        else:
            aspect, solidity = 1.0, 1.0
        reason = ""
        if area < params.min_area_px:
            reason = "small"
        elif area > params.max_area_px:
            reason = "large"
        elif aspect < params.min_aspect:
            reason = "elongated"
        elif solidity < params.min_solidity:
            reason = "not convex"
        elif x0 == 0 or y0 == 0 or x0 + bw >= grey.shape[1] or y0 + bh >= grey.shape[0]:
            # Cut by the image border: its centroid lies inside the dot's true
            # centre by up to a radius, so it cannot give a pose.
            reason = "border"
        blobs.append(Blob(np.array([cx, cy]), area, aspect, solidity, sat, reason == "", reason))
    return blobs, thr


def _grey(image: np.ndarray) -> np.ndarray:

    a = np.asarray(image)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    if a.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {a.dtype}")
    return a


# ---------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------
def estimate_pose(image: np.ndarray, lens: str = C.DEFAULT_LENS,
                  expected: Sequence[ExpectedTarget] | None = None,
                  params: PipelineParams = PipelineParams()) -> PoseResult:
    """Locate the target in one image and estimate its pose.

    Args:
        image: (H, W) uint8 grey image (e.g. :func:`asal_batch.vision.ccd.expose`)
            or an (H, W, 3) uint8 RGB render.
        lens: Lens key (sets the camera matrix).
        expected: Candidate targets from the database (each with expected image
            position, u direction and distance from the end-effector midpoint).
            None: any single pattern is accepted in either orientation, and
            several patterns are ``ambiguous``.
        params: Pipeline parameters.

    Returns:
        The :class:`PoseResult`.
    """
    blobs, thr = find_blobs(image, params)
    res = PoseResult(status="no_target", threshold=thr, blobs=blobs, lens=lens)
    res.saturated = any(b.saturated_px >= params.bled_saturated_px for b in blobs)
    good = [i for i, b in enumerate(blobs) if b.accepted]
    if len(good) > params.max_blobs:
        good = sorted(good, key=lambda i: -blobs[i].area)[:params.max_blobs]
    plausible_rejects = [b for b in blobs if not b.accepted and b.reason != "small"]
    patterns, fits = _disjoint_patterns(blobs, good, lens, params)
    res.patterns = patterns

    if not patterns:
        if res.saturated:
            res.status = "bled"
            res.message = "no pattern and saturated blobs: over-exposed dots bled together (dim the lights)"
        elif good or plausible_rejects:
            res.status = "too_few_dots"
            res.message = f"{len(good)} dot-like blobs, no complete five-dot pattern"
        else:
            res.status = "no_target"
            res.message = "no dot-like blob"
        return res
    chosen, status, message = _choose_pattern(patterns, expected, params)
    if chosen is None:
        res.status, res.message = status, message
        return res
    res.chosen = chosen
    pat = patterns[chosen]

    rv, tv, er = fits[chosen]
    res.status = "ok"
    res.dots_px = pat.dots_px
    res.rvecs, res.tvecs, res.reproj_err_px = rv, tv, er
    res.position = tv[0].copy()
    res.angles = np.array([_angles(r) for r in rv])
    res.angles_ambiguous = bool(er[1] < params.ambiguity_ratio * max(er[0], 1e-9))
    res.message = f"pattern {chosen + 1}/{len(patterns)}"
    return res


def _disjoint_patterns(blobs, good: list[int], lens: str, params: PipelineParams) -> tuple[list, list]:
    """Every 5-subset of the accepted blobs that reads as the pattern, scored by its
    planar-pose fit; then the best-fitting disjoint ones (a dot belongs to one target).

    Returns:
        ``(patterns, fits)``, best fit first; ``fits[k]`` is ``_solve``'s answer for pattern ``k``.
    """
    pts = np.array([blobs[i].centroid for i in good]).reshape(-1, 2)
    areas = np.array([blobs[i].area for i in good], dtype=float)
    found: list[tuple[float, Pattern, tuple]] = []
    for combo in itertools.combinations(range(len(good)), 5):
        pat = identify(pts[list(combo)], areas[list(combo)], params)
        if pat is None:
            continue
        fit = _solve(pat.dots_px, lens)
        if fit is None or fit[2][0] > params.max_reproj_px:
            continue
        pat.blob_indices = tuple(good[combo[j]] for j in pat.blob_indices)
        found.append((float(fit[2][0]), pat, fit))
    found.sort(key=lambda t: t[0])
    patterns: list[Pattern] = []
    fits = []
    used: set[int] = set()
    for _, pat, fit in found:
        if used.intersection(pat.blob_indices):
            continue
        used.update(pat.blob_indices)
        patterns.append(pat)
        fits.append(fit)
    return patterns, fits


def _choose_pattern(patterns: list, expected: Sequence[ExpectedTarget] | None,
                    params: PipelineParams) -> tuple[int | None, str, str]:
    """The pattern the controller wants, by the database expectations and the paper's rule.

    The keyed pattern gives each target's u direction in the image, a second cue
    beside its position: a pattern is matched to the nearest expected target whose
    u it follows (within ``max_roll_deg``); failing that it is "turned" (u
    reversed: a receptacle pointing the other way) or belongs to no expected
    target. Sets each pattern's ``expected_index`` and ``turned``.

    Returns:
        ``(chosen, status, message)``: the chosen pattern's index, or None with
        the failure status and its message.
    """
    if not expected:
        if len(patterns) > 1:
            return None, "ambiguous", f"{len(patterns)} patterns and no database expectation to choose by"
        return 0, "ok", ""
    cos_max = np.cos(np.radians(params.max_roll_deg))
    for p in patterns:
        d = np.array([np.linalg.norm(p.centre_px - np.asarray(e.centre_px)) for e in expected])
        cos = np.array([1.0 if e.u_dir_px is None else float(np.dot(p.u_dir_px, _unit(e.u_dir_px)))
                        for e in expected])
        follows = cos >= cos_max
        if follows.any():
            p.expected_index = int(np.flatnonzero(follows)[np.argmin(d[follows])])
        else:
            nearest = int(np.argmin(d))
            p.turned = bool(cos[nearest] < 0.0)
    candidates = [i for i, p in enumerate(patterns) if p.expected_index >= 0]
    if not candidates:
        if any(p.turned for p in patterns):
            return None, "turned", ("only patterns turned 180 deg from the expected target "
                                    "(a receptacle pointing the other way)")
        return None, "no_target", f"{len(patterns)} patterns, none oriented as an expected target"
    # Several patterns on one expected target: the one nearest its expected
    # image position, if clearly nearer than the next (else ambiguous).
    best: dict[int, tuple[int, bool]] = {}
    for g in sorted({patterns[i].expected_index for i in candidates}):
        members = [i for i in candidates if patterns[i].expected_index == g]
        d = sorted((float(np.linalg.norm(patterns[i].centre_px - np.asarray(expected[g].centre_px))), i)
                   for i in members)
        clear = len(d) == 1 or d[1][0] >= params.match_margin * max(d[0][0], 1.0)
        best[g] = (d[0][1], clear)
    # Paper §7: of the targets found, the one closest to the end-effector midpoint.
    g = min(best, key=lambda j: expected[j].midpoint_distance)
    chosen, clear = best[g]
    if not clear:
        return None, "ambiguous", f"several patterns about equally near expected target {expected[g].name or g}"
    return chosen, "ok", ""


def _solve(dots_px: np.ndarray, lens: str):
    """Both IPPE poses of the pattern: ``(rvecs (2, 3), tvecs (2, 3), rms errors (2,))``.

    None when IPPE finds no pose or puts the target behind the camera.
    """

    n_sol, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        OBJECT_POINTS.astype(np.float64), np.asarray(dots_px, dtype=np.float64), camera_matrix(lens), None,
        flags=cv2.SOLVEPNP_IPPE)
    if n_sol < 1:
        return None
    rv = np.array([np.ravel(r) for r in rvecs])
    tv = np.array([np.ravel(t) for t in tvecs])
    er = np.ravel(np.asarray(errs, dtype=float)) if errs is not None else np.full(len(rv), np.nan)
    if len(rv) == 1:  # degenerate view: IPPE gave one solution; report it twice
        rv, tv, er = np.repeat(rv, 2, 0), np.repeat(tv, 2, 0), np.repeat(er, 2)
    if tv[0, 2] <= 0 or not (np.all(np.isfinite(tv)) and np.all(np.isfinite(er))):
        return None
    return rv[:2], tv[:2], er[:2]


def _angles(rvec: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) of a target pose, as noise.target_angles defines them."""

    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    u_c, n_c = r[:, 0], r[:, 2]
    return np.array([np.arctan2(u_c[1], u_c[0]), np.arctan2(n_c[1], -n_c[2]), np.arctan2(-n_c[0], -n_c[2])])


def expected_from_world(dots_world: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray,
                        lens: str = C.DEFAULT_LENS, midpoint_distance: float = 0.0,
                        name: str = "") -> ExpectedTarget:
    """Expectation of a database target from its dots' world positions.

    Args:
        dots_world: (5, 3) dot centres [m] (e.g. ``Receptacle.target_dots()``
            moved to the frame of ``cam_pos``).
        cam_pos: Camera optical centre (3,) [m].
        cam_rot: Camera rotation, columns = OpenCV axes (3, 3).
        lens: Lens key.
        midpoint_distance: Target distance from the end-effector midpoint [m].
        name: Label.

    Returns:
        The :class:`ExpectedTarget`.
    """
    px, _ = project_world(np.asarray(dots_world, dtype=float), cam_pos, cam_rot, N.intrinsics(lens))
    return ExpectedTarget.from_dots(px, midpoint_distance, name)


def annotate(image: np.ndarray, result: PoseResult, axis_length: float = 0.75 * C.INCH) -> np.ndarray:
    """Draw the detected blobs, the identified dots and the pose axes.

    Args:
        image: (H, W) grey or (H, W, 3) RGB uint8 image the result came from.
        result: Its :class:`PoseResult`.
        axis_length: Length of the drawn target axes [m].

    Returns:
        A new (H, W, 3) RGB uint8 image: rejected blobs in red, accepted in
        yellow, the chosen pattern's dots numbered in TARGET_DOTS_IN order (key
        dot in magenta), u/v/w axes of IPPE solution 0 (red/green/blue) and of
        solution 1 (thin; ``cv2.drawFrameAxes`` colours are BGR, so on this RGB
        image x shows blue and z red), and the status line.
    """

    a = np.asarray(image)
    out = cv2.cvtColor(a, cv2.COLOR_GRAY2RGB) if a.ndim == 2 else a.copy()
    for b in result.blobs:
        if b.area < 3:
            continue
        c = tuple(round(x) for x in b.centroid)
        colour = (255, 220, 0) if b.accepted else (255, 40, 40)
        cv2.drawMarker(out, c, colour, cv2.MARKER_CROSS, 8, 1, cv2.LINE_AA)
    if result.dots_px is not None:
        for j, p in enumerate(result.dots_px):
            c = tuple(round(x) for x in p)
            colour = (255, 0, 255) if j == KEY_INDEX else (0, 255, 0)
            cv2.circle(out, c, 6, colour, 1, cv2.LINE_AA)
            cv2.putText(out, str(j), (c[0] + 7, c[1] - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    if result.ok:
        k = camera_matrix(result.lens)
        cv2.drawFrameAxes(out, k, None, result.rvecs[1], result.tvecs[1], axis_length, 1)
        cv2.drawFrameAxes(out, k, None, result.rvecs[0], result.tvecs[0], axis_length, 2)
        x, y, z = (result.position / C.INCH)
        text = f"ok  x {x:+.2f} y {y:+.2f} z {z:.2f} in  reproj {result.reproj_err_px[0]:.2f} px"
    else:
        text = f"{result.status}: {result.message}"
    cv2.putText(out, text, (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    return out
