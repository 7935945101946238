"""Pinhole camera with optional OpenCV distortion.

Pixel coordinates are 0-based: the centre of the top-left pixel is (0, 0), so the SPEED
principal point is (960, 600). Distortion follows OpenCV's (k1, k2, p1, p2, k3) model on
normalised coordinates, then K.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from jaxpose.errors import JaxposeInputError
from jaxpose.io import read_json

SPEED_WIDTH, SPEED_HEIGHT = 1920, 1200
SPEED_FOCAL_M = 0.0176
SPEED_PIXEL_PITCH_M = 5.86e-6


@dataclasses.dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3, 3), distortion ``dist`` (5,) and the image size in pixels.

    A pytree: ``K`` and ``dist`` are leaves (so a camera can be traced, and differentiated
    through), ``width`` and ``height`` are static.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    @classmethod
    def speed(cls) -> "Camera":
        """The SPEED camera: 1920 x 1200, f = 17.6 mm, 5.86 um pixels, no distortion."""
        f = SPEED_FOCAL_M / SPEED_PIXEL_PITCH_M
        K = np.array([[f, 0.0, SPEED_WIDTH / 2], [0.0, f, SPEED_HEIGHT / 2], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.zeros(5), width=SPEED_WIDTH, height=SPEED_HEIGHT)

    @classmethod
    def from_json(cls, path: str | Path) -> "Camera":
        """Read a SPEED+ ``camera.json`` (cameraMatrix, distCoeffs, Nu, Nv)."""
        path = Path(path)
        raw = read_json(path, "camera file")
        if not isinstance(raw, dict):
            raise JaxposeInputError(f"{path}: expected a JSON object with the camera keys")
        for key in ("cameraMatrix", "Nu", "Nv"):
            if key not in raw:
                raise JaxposeInputError(
                    f"{path}: missing key {key!r} (a SPEED+ camera.json has "
                    "fx, fy, Nu, Nv, ppx, ppy, cameraMatrix, distCoeffs)"
                )
        try:
            K = np.asarray(raw["cameraMatrix"], dtype=np.float64)
            dist = np.asarray(raw.get("distCoeffs", np.zeros(5)), dtype=np.float64).ravel()
            width, height = int(raw["Nu"]), int(raw["Nv"])
        except (TypeError, ValueError) as e:
            raise JaxposeInputError(f"{path}: camera values are not numbers ({e})") from e
        if K.shape != (3, 3):
            raise JaxposeInputError(f"{path}: 'cameraMatrix' must be 3x3, got shape {K.shape}")
        if dist.size > 5:
            raise JaxposeInputError(
                f"{path}: 'distCoeffs' has {dist.size} values; only k1, k2, p1, p2, k3 are supported"
            )
        dist = np.pad(dist, (0, 5 - dist.size))
        cam = cls(K=K, dist=dist, width=width, height=height)
        cam.validate(str(path))
        return cam

    def validate(self, where: str = "camera") -> None:
        K, dist = np.asarray(self.K), np.asarray(self.dist)
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
            raise JaxposeInputError(f"{where}: K or distortion coefficients are not finite")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
            raise JaxposeInputError(f"{where}: K is not an upper-triangular pinhole matrix: {K.tolist()}")
        if self.width <= 0 or self.height <= 0:
            raise JaxposeInputError(f"{where}: image size {self.width}x{self.height} is not positive")

    def scaled(self, scale: float) -> "Camera":
        """The camera of the image resized by ``scale`` (as ``cv2.resize`` does it).

        Resizing maps pixel centres, ``u' = s (u + 0.5) - 0.5``, so the principal point
        shifts by half a pixel as well as scaling; ignoring that biases every keypoint.
        """
        width = int(round(self.width * scale))
        height = int(round(self.height * scale))
        sx, sy = width / self.width, height / self.height
        K = np.array(self.K, dtype=np.float64, copy=True)
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
        return Camera(K=K, dist=np.array(self.dist, copy=True), width=width, height=height)

    def to_json(self, pixel_pitch_m: float = SPEED_PIXEL_PITCH_M) -> dict:
        """The SPEED+ ``camera.json`` dictionary of this camera."""
        K = np.asarray(self.K)
        return {
            "Nu": int(self.width),
            "Nv": int(self.height),
            "ppx": pixel_pitch_m,
            "ppy": pixel_pitch_m,
            "fx": float(K[0, 0] * pixel_pitch_m),
            "fy": float(K[1, 1] * pixel_pitch_m),
            "cameraMatrix": K.tolist(),
            "distCoeffs": np.asarray(self.dist).tolist(),
        }


jax.tree_util.register_dataclass(Camera, data_fields=["K", "dist"], meta_fields=["width", "height"])
