"""Pose from 2D-3D landmark correspondences: RANSAC PnP initialisation, LMPE and SA-LMPE."""

from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.lmpe import (
    LMPEResult,
    huber_rescale,
    lmpe,
    pose_std,
    reprojection,
    robust_residuals,
)
from jaxpose.pose.ransac import PnPInit, ransac_pnp
from jaxpose.pose.salmpe import SALMPEResult, Schedule, salmpe, salmpe_jit

__all__ = [
    "Correspondences",
    "LMPEResult",
    "PnPInit",
    "RefineConfig",
    "SALMPEResult",
    "Schedule",
    "huber_rescale",
    "lmpe",
    "pose_std",
    "ransac_pnp",
    "reprojection",
    "robust_residuals",
    "salmpe",
    "salmpe_jit",
]
