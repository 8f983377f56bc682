"""Sensing: the camera model and the sensors the controller talks to.

``camera``  pinhole model of the end-effector CCD camera (OpenCV frame).
``noise``   the statistical camera model of the pose estimator (``noise`` sensor).
``ccd``     the CCD model applied to rendered frames (exposure, saturation, bleeding, noise).
``pipeline`` the OpenCV pose pipeline on camera images (the ``vision`` sensor's estimator).

``ccd`` and ``pipeline`` need OpenCV and are imported on use
(``from asal_batch.sensing import pipeline``), so the batch path does not load them.
"""

from asal_batch.sensing.camera import (
    CameraIntrinsics,
    camera_to_world,
    field_of_view_deg,
    intrinsics,
    project,
    rotation_from_mujoco,
    vector_to_camera,
    world_to_camera,
)
from asal_batch.sensing.noise import (
    ImageObservation,
    NoiseModelParams,
    Selection,
    TargetView,
    observe,
    select_target,
    variable_intensity,
)

__all__ = [
    "CameraIntrinsics",
    "ImageObservation",
    "NoiseModelParams",
    "Selection",
    "TargetView",
    "camera_to_world",
    "field_of_view_deg",
    "intrinsics",
    "observe",
    "project",
    "rotation_from_mujoco",
    "select_target",
    "variable_intensity",
    "vector_to_camera",
    "world_to_camera",
]
