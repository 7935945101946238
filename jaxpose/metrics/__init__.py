"""Scores of the paper and of the Kelvins challenges, and the submission CSV."""

from jaxpose.metrics.boxes import box_iou, iou_report
from jaxpose.metrics.submission import read_submission, write_submission
from jaxpose.metrics.pose import (
    SPEC2021_Q_THRESHOLD_DEG,
    SPEC2021_T_THRESHOLD,
    kpec_score,
    pose_report,
    rotation_error_deg,
    rotation_error_rad,
    spec2021_score,
    translation_error,
    translation_score,
)

__all__ = [
    "SPEC2021_Q_THRESHOLD_DEG",
    "SPEC2021_T_THRESHOLD",
    "box_iou",
    "iou_report",
    "kpec_score",
    "pose_report",
    "read_submission",
    "rotation_error_deg",
    "rotation_error_rad",
    "spec2021_score",
    "translation_error",
    "translation_score",
    "write_submission",
]
