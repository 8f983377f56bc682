"""The validation's acceptance criteria and the judging constants shared by its modules.

The held-out cells of the grid check the calibrated statistical camera model
against the rendered-image pipeline by these criteria: per-axis spread within
20 %, bias within 0.02 in, detection probability within 0.05. Errors are in
the camera frame (OpenCV axes: x right, y down, z forward = range).
"""

from __future__ import annotations

import math

#: Acceptance criteria of the held-out cells.
SPREAD_TOLERANCE = 0.20  # |model sd / pipeline sd - 1|
BIAS_TOLERANCE_IN = 0.02  # |model bias - pipeline bias| [in]
DETECTION_TOLERANCE = 0.05  # |model P - pipeline rate|
#: Fewest pipeline poses in a cell for its spread and bias to be judged.
#: choice: 50, where a cell whose errors are normal and whose model is exact
#: fails the 20 % spread criterion by sampling alone with probability 4.7 %
#: (chi-square; 58 % from 5 poses, 22 % from 20, 0.2 % from 120).
MIN_POSES = 50
#: Replicates of the report's sampling check
#: (:func:`asal_batch.vision.validation.acceptance.exact_model_misses`).
#: choice: 200 (about 20 s on the full grid; the mean misses to about +/-0.07).
EXACT_MODEL_REPS = 200
#: |Standardised error| beyond which a detected image counts as an outlier in
#: :func:`asal_batch.vision.validation.acceptance.outlier_onset_table`.
#: choice: 4: a regular model image passes it on one of its three axes with
#: probability 2e-4, one drawn as a 5x outlier with probability 0.8, so the
#: table's rate reads as the outlier fraction.
OUTLIER_Z = 4.0
#: Bin edges of the brightest dot's model exposure in that table: fine
#: around 1, where a clipped dot's plateau starts to bloom.
OUTLIER_EXPOSURE_BINS = (0.0, 0.85, 0.9, 0.95, 0.975, 1.0, 1.025, 1.05, 1.1, 1.2, 1.5, math.inf)
#: Camera axes of the errors, and their labels in the figures.
AXES = ("x", "y", "z")
AXIS_LABELS = {"x": "camera x (lateral)", "y": "camera y (vertical)", "z": "camera z (range)"}


def det_pass(diff: float) -> bool:
    """Whether a detection difference (model probability - pipeline rate) meets :data:`DETECTION_TOLERANCE`."""
    return bool(abs(diff) <= DETECTION_TOLERANCE)


def spread_pass(ratio: float) -> bool:
    """Whether a spread ratio (model sd / pipeline sd) meets :data:`SPREAD_TOLERANCE`."""
    return bool(abs(ratio - 1.0) <= SPREAD_TOLERANCE)


def bias_pass(diff_in: float) -> bool:
    """Whether a bias difference [in] (model - pipeline) meets :data:`BIAS_TOLERANCE_IN`."""
    return bool(abs(diff_in) <= BIAS_TOLERANCE_IN)
