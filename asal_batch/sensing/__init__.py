"""The batch camera model: what the end-effector cameras report, jitted in JAX.

This package is the statistical sensor of the batch runs (no OpenCV, no
renderer; those are in :mod:`asal_batch.vision`). Its public names are
exported here, so users and the other packages write
``from asal_batch import sensing`` and ``sensing.observe(...)`` whatever module
of this package defines them. Its modules, each of one concern:

* :mod:`~asal_batch.sensing.camera`: the pinhole camera (frames, projection);
* :mod:`~asal_batch.sensing.params`: :class:`NoiseModelParams`;
* :mod:`~asal_batch.sensing.target`: the dot pattern and the angle convention;
* :mod:`~asal_batch.sensing.exposure`: lighting (and failed lamps), lit and bled, the bloom law;
* :mod:`~asal_batch.sensing.fabrication`: fabrication errors, fit acceptance;
* :mod:`~asal_batch.sensing.target_level`: the target-level position model;
* :mod:`~asal_batch.sensing.planar_pose`: the pipeline's IPPE solver in JAX;
* :mod:`~asal_batch.sensing.dot_model`: the dot-level position model;
* :mod:`~asal_batch.sensing.observe`: one image (:func:`observe`) and target
  identification (:func:`select_target`);
* :mod:`~asal_batch.sensing.numerics`: numeric guards.
"""

from asal_batch.sensing.camera import (
    CameraIntrinsics,
    intrinsics,
    field_of_view_deg,
    world_to_camera,
    vector_to_camera,
    camera_to_world,
    project,
    rotation_from_mujoco,
)
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.target import (
    DOT_UV,
    DOT_RADIUS,
    TARGET_EXTENT,
    BLEED_PAIR,
    BLEED_GAP,
    TargetView,
    target_angles,
    wrap_angle,
)
from asal_batch.sensing.exposure import (
    LIGHT_REF_RANGE,
    SIZE_REF,
    HOUSING_LIGHTS_CAM,
    BLOOM_PX_PER_FULLWELL,
    BLOOM_COLUMN_STRETCH,
    OVERSIZE_REACH_RADII,
    PAIR_REACH_RADII,
    Exposures,
    variable_intensity,
    lamp_loss,
    housing_share,
    log_exposure,
    reference_radiance,
    dot_log_exposures,
    exposure_terms,
    detection_probabilities,
    bloom_threshold_factor,
    log_image_scale,
)
from asal_batch.sensing.fabrication import (
    fabrication_terms,
    fit_probability,
    fit_probability_px,
)
from asal_batch.sensing.planar_pose import (
    planar_pose_branches,
    planar_pose,
)
from asal_batch.sensing.dot_model import (
    DOT_OUTLIER_WIDTH,
    DOT_BLOOM_COMMON_WIDTH,
    DOT_BLOOM_SECOND_EXPOSURE,
    DOT_BLOOM_SECOND_GAIN,
    dot_image_points,
    dot_sigma,
    dot_saturation,
    dot_bloom_common_weight,
    dot_bloom_common_sigma,
    dot_outlier_probability,
    apparent_dot_centre,
    dot_pose_sensitivity,
    dot_pose_gains,
    dot_position_sigma,
    dot_level_position,
)
from asal_batch.sensing.observe import (
    ImageObservation,
    Selection,
    visibility,
    observe,
    select_target,
    observe_candidates,
    choose_target,
)

__all__ = [
    "BLEED_GAP",
    "BLEED_PAIR",
    "BLOOM_COLUMN_STRETCH",
    "BLOOM_PX_PER_FULLWELL",
    "CameraIntrinsics",
    "DOT_BLOOM_COMMON_WIDTH",
    "DOT_BLOOM_SECOND_EXPOSURE",
    "DOT_BLOOM_SECOND_GAIN",
    "DOT_OUTLIER_WIDTH",
    "DOT_RADIUS",
    "DOT_UV",
    "Exposures",
    "HOUSING_LIGHTS_CAM",
    "ImageObservation",
    "LIGHT_REF_RANGE",
    "NoiseModelParams",
    "OVERSIZE_REACH_RADII",
    "PAIR_REACH_RADII",
    "SIZE_REF",
    "Selection",
    "TARGET_EXTENT",
    "TargetView",
    "apparent_dot_centre",
    "bloom_threshold_factor",
    "camera_to_world",
    "choose_target",
    "detection_probabilities",
    "dot_bloom_common_sigma",
    "dot_bloom_common_weight",
    "dot_image_points",
    "dot_level_position",
    "dot_log_exposures",
    "dot_outlier_probability",
    "dot_pose_gains",
    "dot_pose_sensitivity",
    "dot_position_sigma",
    "dot_saturation",
    "dot_sigma",
    "exposure_terms",
    "fabrication_terms",
    "field_of_view_deg",
    "fit_probability",
    "fit_probability_px",
    "intrinsics",
    "log_exposure",
    "log_image_scale",
    "observe",
    "observe_candidates",
    "planar_pose",
    "planar_pose_branches",
    "project",
    "reference_radiance",
    "rotation_from_mujoco",
    "select_target",
    "target_angles",
    "float_tiny",
    "housing_share",
    "lamp_loss",
    "variable_intensity",
    "vector_to_camera",
    "visibility",
    "wrap_angle",
    "world_to_camera",
]
