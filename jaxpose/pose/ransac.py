"""Initial poses by RANSAC PnP (OpenCV), image by image on the NumPy side.

Per image: RANSAC with the AP3P kernel (minimal sets of 4: 3 to solve, 1 to choose among
the up to 4 solutions) over the landmarks with confidence above the threshold; if that
fails, RANSAC over all finite landmarks; if that fails too, EPnP over them. A pose counts
only if it is finite and puts every landmark it was fitted to in front of the camera.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from jaxpose.errors import JaxposeInputError
from jaxpose.pose.config import RefineConfig

# Stage that produced each pose (PnPInit.stage).
RANSAC_CONFIDENT, RANSAC_ALL, EPNP, FAILED = 0, 1, 2, -1


class PnPInit(NamedTuple):
    q: np.ndarray  # (B, 4) scalar-first body -> camera; identity where failed
    t: np.ndarray  # (B, 3) metres; zero where failed
    success: np.ndarray  # (B,) bool
    stage: np.ndarray  # (B,) int, see RANSAC_CONFIDENT ... FAILED


def _rotvec_to_quat(rvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rvec))
    axis = rvec / angle if angle > 0 else np.zeros(3)
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    return q if q[0] >= 0 else -q


def _pose_ok(rvec, tvec, X: np.ndarray) -> bool:
    if rvec is None or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return False
    R, _ = cv2.Rodrigues(rvec)
    return bool(np.all((X @ R.T + tvec.ravel())[:, 2] > 0))


def _ransac(X, z, K, dist, config: RefineConfig):
    if len(X) < 4:
        return None
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        X,
        z,
        K,
        dist,
        iterationsCount=config.ransac_iterations,
        reprojectionError=config.ransac_reproj_px,
        confidence=config.ransac_confidence,
        flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or inliers is None or len(inliers) < 4 or not _pose_ok(rvec, tvec, X[inliers.ravel()]):
        return None
    return rvec, tvec


def _epnp(X, z, K, dist):
    if len(X) < 4:
        return None
    ok, rvec, tvec = cv2.solvePnP(X, z, K, dist, flags=cv2.SOLVEPNP_EPNP)
    return (rvec, tvec) if ok and _pose_ok(rvec, tvec, X) else None


def pnp_one(points2d, points3d, K, dist, confidence, config: RefineConfig):
    """(q, t, stage) of one image; stage FAILED with the identity pose if every stage fails."""
    finite = np.all(np.isfinite(points2d), -1) & np.all(np.isfinite(points3d), -1)
    confident = finite & (confidence > config.conf_threshold)
    X, z = points3d.astype(np.float64), points2d.astype(np.float64)
    attempts = (
        (RANSAC_CONFIDENT, lambda: _ransac(X[confident], z[confident], K, dist, config)),
        (RANSAC_ALL, lambda: _ransac(X[finite], z[finite], K, dist, config)),
        (EPNP, lambda: _epnp(X[finite], z[finite], K, dist)),
    )
    for stage, attempt in attempts:
        pose = attempt()
        if pose is not None:
            return _rotvec_to_quat(pose[0].ravel()), pose[1].ravel(), stage
    return np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), FAILED


def ransac_pnp(
    points2d: np.ndarray,
    points3d: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    config: RefineConfig = RefineConfig(),
) -> PnPInit:
    """Initial poses of a batch: points2d (B, N, 2) pixels, points3d (N, 3) metres,
    confidence (B, N) (all 1 if None)."""
    points2d = np.asarray(points2d, dtype=np.float64)
    points3d = np.asarray(points3d, dtype=np.float64)
    if points2d.ndim != 3 or points2d.shape[2] != 2 or points3d.shape != (points2d.shape[1], 3):
        raise JaxposeInputError(
            f"ransac_pnp: points2d must be (B, N, 2) and points3d (N, 3), got {points2d.shape} and {points3d.shape}"
        )
    B, N, _ = points2d.shape
    confidence = np.ones((B, N)) if confidence is None else np.asarray(confidence, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    poses = [pnp_one(points2d[b], points3d, K, dist, confidence[b], config) for b in range(B)]
    q, t, stage = (np.stack(x) for x in zip(*poses))
    return PnPInit(q=q, t=t, success=stage != FAILED, stage=stage)
