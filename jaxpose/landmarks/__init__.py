"""The landmark model: triangulation from annotations; ground-truth landmarks and boxes."""

from jaxpose.landmarks.ground_truth import landmark_boxes, project_landmarks
from jaxpose.landmarks.triangulation import (
    Annotations,
    Landmarks,
    read_annotations,
    read_landmarks,
    reprojection_residuals,
    triangulate,
    triangulate_linear,
    write_landmarks,
)

__all__ = [
    "Annotations",
    "Landmarks",
    "landmark_boxes",
    "project_landmarks",
    "read_annotations",
    "read_landmarks",
    "reprojection_residuals",
    "triangulate",
    "triangulate_linear",
    "write_landmarks",
]
