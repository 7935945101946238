"""Multi-view triangulation of the landmark model (paper §3.1).

Given hand annotations z_ij of landmark i in image j and the ground-truth poses T_j*,
solve  min_x sum_ij || z_ij - pi_{T_j*}(x_i) ||^2  -- a linear (DLT) start in normalised
coordinates, then Levenberg-Marquardt with optimistix on the pixel residuals (which also
accounts for lens distortion, which the DLT ignores).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera, project, quat_to_rotmat
from jaxpose.io import atomic_write_json, read_json

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Annotations:
    """2D clicks of N landmarks in V images (NaN and ``mask=False`` where not annotated)."""

    names: tuple[str, ...]
    filenames: tuple[str, ...]
    points: np.ndarray  # (V, N, 2) 0-based pixels of the images as stored
    mask: np.ndarray  # (V, N) bool


@dataclasses.dataclass(frozen=True)
class Landmarks:
    """The triangulated landmark model that everything downstream uses."""

    names: tuple[str, ...]
    points: np.ndarray  # (N, 3) metres, body frame
    rms_px: np.ndarray | None = None  # (N,) reprojection RMS over the annotated views
    n_views: np.ndarray | None = None  # (N,)


def read_annotations(path: str | Path) -> Annotations:
    """Read ``landmarks_2d.json``: ``{"landmark_names": [...], "annotations":
    [{"filename": ..., "points": [[u, v] | null, ...]}, ...]}``."""
    path = Path(path)
    raw = read_json(path, "annotation file")
    for key in ("landmark_names", "annotations"):
        if not isinstance(raw, dict) or key not in raw:
            raise JaxposeInputError(f"{path}: missing key {key!r}")
    names = tuple(str(n) for n in raw["landmark_names"])
    n = len(names)
    filenames, points = [], []
    for j, entry in enumerate(raw["annotations"]):
        where = f"{path}: annotation {j}"
        if not isinstance(entry, dict) or "filename" not in entry or "points" not in entry:
            raise JaxposeInputError(f"{where}: needs keys 'filename' and 'points'")
        where = f"{where} ({entry['filename']})"
        pts = entry["points"]
        if not isinstance(pts, list) or len(pts) != n:
            raise JaxposeInputError(f"{where}: expected {n} points (one per landmark name, null if unseen)")
        row = np.full((n, 2), np.nan)
        for i, p in enumerate(pts):
            if p is None:
                continue
            try:
                row[i] = np.asarray(p, dtype=np.float64).reshape(2)
            except (TypeError, ValueError):
                raise JaxposeInputError(f"{where}: point {i} ({names[i]}) is not [u, v] or null: {p!r}") from None
            if not np.all(np.isfinite(row[i])):
                raise JaxposeInputError(f"{where}: point {i} ({names[i]}) is not finite: {p!r}")
        filenames.append(str(entry["filename"]))
        points.append(row)
    if not points:
        raise JaxposeInputError(f"{path}: no annotations")
    points = np.stack(points)
    return Annotations(names, tuple(filenames), points, ~np.isnan(points[..., 0]))


def _dlt(rays: np.ndarray, mask: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Linear triangulation of one point: rays (V, 2) normalised coords, P (V, 3, 4)."""
    rows = []
    for (x, y), Pj in zip(rays[mask], P[mask]):
        rows.append(x * Pj[2] - Pj[0])
        rows.append(y * Pj[2] - Pj[1])
    A = np.stack(rows)
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    vt = np.linalg.svd(A)[2]
    X = vt[-1]
    return X[:3] / X[3]


def _max_ray_angle_deg(X: np.ndarray, centres: np.ndarray) -> float:
    d = X[None] - centres
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def triangulate_linear(
    ann: Annotations,
    q: np.ndarray,
    t: np.ndarray,
    camera: Camera,
    *,
    min_views: int = 2,
    min_ray_angle_deg: float = 1.0,
) -> np.ndarray:
    """DLT start for every landmark, checking that each is triangulable.

    Raises ``JaxposeInputError`` naming the landmark if it has fewer than ``min_views``
    annotated views, if its viewing rays are within ``min_ray_angle_deg`` of each other
    (no depth information), or if the solution lies behind an annotating camera.
    """
    R = np.asarray(quat_to_rotmat(jnp.asarray(q)))
    t = np.asarray(t, dtype=np.float64)
    P = np.concatenate([R, t[:, :, None]], axis=2)
    centres = -np.einsum("vji,vj->vi", R, t)
    X = np.zeros((len(ann.names), 3))
    for i, name in enumerate(ann.names):
        m = ann.mask[:, i]
        if m.sum() < min_views:
            raise JaxposeInputError(
                f"landmark {i} ({name}): annotated in {int(m.sum())} image(s); triangulation needs {min_views}"
            )
        pix = ann.points[m, i].reshape(-1, 1, 2)
        rays = np.full((len(m), 2), np.nan)
        rays[m] = cv2.undistortPoints(pix, np.asarray(camera.K), np.asarray(camera.dist)).reshape(-1, 2)
        X[i] = _dlt(rays, m, P)
        angle = _max_ray_angle_deg(X[i], centres[m])
        if not np.all(np.isfinite(X[i])) or angle < min_ray_angle_deg:
            raise JaxposeInputError(
                f"landmark {i} ({name}): degenerate geometry, its {int(m.sum())} views see it from "
                f"directions at most {angle:.3g} deg apart (need {min_ray_angle_deg})"
            )
        depths = (np.einsum("vij,j->vi", R[m], X[i]) + t[m])[:, 2]
        if np.any(depths <= 0):
            raise JaxposeInputError(
                f"landmark {i} ({name}): triangulated behind {int((depths <= 0).sum())} of the cameras "
                "that annotate it (inconsistent annotations or poses)"
            )
    return X


def reprojection_residuals(
    X: Float[Array, "n 3"],
    z: Float[Array, "v n 2"],
    mask: Bool[Array, "v n"],
    q: Float[Array, "v 4"],
    t: Float[Array, "v 3"],
    camera: Camera,
) -> Float[Array, "v n 2"]:
    """pi_{T_j}(x_i) - z_ij, zero where not annotated."""
    z = jnp.where(mask[..., None], z, 0.0)
    r = project(q, t, jnp.broadcast_to(X, (q.shape[0],) + X.shape), camera) - z
    return jnp.where(mask[..., None], r, 0.0)


def _residuals_fn(X, args):
    return reprojection_residuals(X, *args)


def triangulate(
    ann: Annotations,
    q: np.ndarray,
    t: np.ndarray,
    camera: Camera,
    *,
    min_views: int = 2,
    min_ray_angle_deg: float = 1.0,
    max_steps: int = 200,
) -> Landmarks:
    """Triangulate every landmark from the annotated views with their known poses."""
    X0 = triangulate_linear(ann, q, t, camera, min_views=min_views, min_ray_angle_deg=min_ray_angle_deg)
    args = (jnp.asarray(np.nan_to_num(ann.points)), jnp.asarray(ann.mask), jnp.asarray(q), jnp.asarray(t), camera)
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
    # Data goes in through ``args`` so that optimistix's compiled solve is reused across calls.
    sol = optx.least_squares(_residuals_fn, solver, jnp.asarray(X0), args, max_steps=max_steps, throw=False)
    X = np.asarray(sol.value)
    if sol.result != optx.RESULTS.successful:
        log.warning("triangulation stopped before converging (%s steps)", int(sol.stats["num_steps"]))
    if not np.all(np.isfinite(X)):
        raise JaxposeInputError("triangulation diverged (non-finite landmarks); check the annotations")
    r = np.asarray(_residuals_fn(jnp.asarray(X), args))
    sq = np.sum(r**2, axis=-1)
    n_views = ann.mask.sum(axis=0)
    rms = np.sqrt(sq.sum(axis=0) / n_views)
    return Landmarks(names=ann.names, points=X, rms_px=rms, n_views=n_views)


def write_landmarks(path: str | Path, lm: Landmarks, **extra) -> Path:
    """Write ``landmarks.json`` atomically (points in metres, body frame)."""
    obj = {
        "names": list(lm.names),
        "points_m": np.asarray(lm.points).tolist(),
        **({"rms_px": np.asarray(lm.rms_px).tolist()} if lm.rms_px is not None else {}),
        **({"n_views": np.asarray(lm.n_views).astype(int).tolist()} if lm.n_views is not None else {}),
        **extra,
    }
    return atomic_write_json(path, obj)


def read_landmarks(path: str | Path) -> Landmarks:
    path = Path(path)
    raw = read_json(path, "landmark file")
    for key in ("names", "points_m"):
        if not isinstance(raw, dict) or key not in raw:
            raise JaxposeInputError(f"{path}: missing key {key!r}")
    try:
        points = np.asarray(raw["points_m"], dtype=np.float64)
    except (TypeError, ValueError):
        raise JaxposeInputError(f"{path}: 'points_m' must be a list of [x, y, z]") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) != len(raw["names"]):
        raise JaxposeInputError(f"{path}: 'points_m' must be one [x, y, z] per name, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise JaxposeInputError(f"{path}: 'points_m' has non-finite values")
    opt = {k: np.asarray(raw[k]) for k in ("rms_px", "n_views") if k in raw}
    return Landmarks(names=tuple(raw["names"]), points=points, **opt)
