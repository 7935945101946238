"""Camera, rotations and projection in the SPEED convention; box overlap."""

from jaxpose.geometry.boxes import box_iou
from jaxpose.geometry.camera import Camera
from jaxpose.geometry.projection import (
    camera_to_pixels,
    depth,
    distort,
    distort_xy,
    project,
    project_rotmat,
    transform,
)
from jaxpose.geometry.rotations import (
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_rotmat,
    quat_to_rotvec,
    rotation_angle_between,
    rotmat_to_quat,
    rotmat_to_rotvec,
    rotvec_to_quat,
    rotvec_to_rotmat,
    skew,
)

__all__ = [
    "Camera",
    "box_iou",
    "camera_to_pixels",
    "depth",
    "distort",
    "distort_xy",
    "project",
    "project_rotmat",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "quat_to_rotmat",
    "quat_to_rotvec",
    "rotation_angle_between",
    "rotmat_to_quat",
    "rotmat_to_rotvec",
    "rotvec_to_quat",
    "rotvec_to_rotmat",
    "skew",
    "transform",
]
