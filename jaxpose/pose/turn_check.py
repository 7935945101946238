"""A refined pose checked against its quarter turns about the body's z axis, by the antennas.

Seen along its z axis (the solar panel's normal) the Tango body is nearly square: its eight
corners, and a landmark net's points on them, fit the pose turned by 90, 180 or 270 degrees
about that axis almost as well as the true one, and most of the landmark stage's rotation
flips are such turns (docs/results.md, "2026-12-18 15:50"). Only the three antennas break the
symmetry, and the net's points do not: it puts the antenna tips where the turned satellite
would have them. The image does: an antenna is a thin line off the body, and at the true pose
the projected antenna segments lie on those lines, at a turned pose mostly on background.

So each turn is scored by the image's line contrast along its projected antenna segments (the
mean absolute difference between the segment's pixels and those a few antenna widths to
either side), where they stand clear of the projected body and inside the frame; the pose is
replaced by the turn whose contrast is at least ``ratio`` times its own. At the true poses of
the synthetic set's held-out folds the true pose has the highest contrast of its four turns
on 96-97% of the images, and a turn has 2x the true pose's on 1 in 800 (docs/results.md,
"2026-12-25 00:00"). The turned pose is not refined again: the corners it maps onto the
image's corners were the flipped pose's fit.

Host code (OpenCV's bilinear sampling of each image), after SA-LMPE: a discrete choice per
image, outside the differentiable refinement.
"""

from __future__ import annotations

from typing import Callable

import cv2
import jax.numpy as jnp
import numpy as np
from jaxtyping import Bool, Float, Int

from jaxpose.data.tango import ANTENNA_BASES, ANTENNA_RADIUS, ANTENNA_TIPS, BODY_CORNERS, PANEL_CORNERS
from jaxpose.geometry import Camera, depth, project, quat_multiply, quat_to_rotmat

TURNS = 4
# Samples along each antenna, base to tip.
SAMPLES = 24
# The contrast's side samples, this many antenna diameters off the segment (at least
# MIN_OFFSET_PX): clear of the antenna's own blur, near enough to see the same background.
OFFSET_DIAMETERS = 1.5
MIN_OFFSET_PX = 2.0
# A sample counts if it is at least this far outside the projected corners' hull (the body
# and panel, whose own edges and shading would score) and inside the frame.
CLEARANCE_PX = 1.5
# An antenna is scored on at least this many samples, and only if its projection is this long.
MIN_SAMPLES = 3
MIN_LENGTH_PX = 2.0

_CORNERS = np.array(PANEL_CORNERS + BODY_CORNERS)
_TIPS = np.array(ANTENNA_TIPS)


def _quarter_turn_quats() -> np.ndarray:
    half = np.arange(TURNS) * np.pi / TURNS  # half of k * 90 degrees
    return np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], axis=-1)


def quarter_turns(
    q: Float[np.ndarray, "b 4"], t: Float[np.ndarray, "b 3"], points3d: Float[np.ndarray, "n 3"]
) -> tuple[Float[np.ndarray, "b 4 4"], Float[np.ndarray, "b 4 3"]]:
    """Each pose turned by 0, 90, 180 and 270 degrees about the body z axis through the model
    corners' centroid c: R_k = R(q) Rz(k 90deg), t_k = t + R(q) c - R_k c (c stays put)."""
    q, t = jnp.asarray(q), jnp.asarray(t)
    qk = quat_multiply(q[:, None], jnp.asarray(_quarter_turn_quats())[None])
    qk = qk * jnp.where(qk[..., :1] < 0, -1.0, 1.0)
    c = jnp.asarray(points3d)[_CORNERS].mean(0)
    tk = t[:, None] + (quat_to_rotmat(q) @ c)[:, None] - jnp.einsum("bkij,j->bki", quat_to_rotmat(qk), c)
    return np.asarray(qk), np.asarray(tk)


def antenna_points(points3d: Float[np.ndarray, "n 3"]) -> Float[np.ndarray, "3 s 3"]:
    """Samples along each antenna, from its base on the body to its tip (the model's landmark)."""
    s = np.linspace(0.0, 1.0, SAMPLES)[None, :, None]
    return ANTENNA_BASES[:, None] + s * (np.asarray(points3d)[_TIPS][:, None] - ANTENNA_BASES[:, None])


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    m = uv.astype(np.float32)
    return cv2.remap(image, m[None, :, 0], m[None, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)[0]


def antenna_contrast(
    image: Float[np.ndarray, "h w"],
    antennas_uv: Float[np.ndarray, "3 s 2"],
    antennas_z: Float[np.ndarray, "3 s"],
    corners_uv: Float[np.ndarray, "8 2"],
    focal_px: float,
) -> float:
    """The mean over the antennas that can be scored of the mean |I(segment) - mean of I at
    the two side samples| (grey levels); NaN if none can (all hidden behind the body's
    projection, outside the frame, or foreshortened to a point)."""
    h, w = image.shape
    if not (np.all(np.isfinite(corners_uv)) and np.all(np.isfinite(antennas_uv)) and np.all(antennas_z > 0)):
        return float("nan")
    hull = cv2.convexHull(corners_uv.astype(np.float32))
    scores = []
    for uv, z in zip(antennas_uv, antennas_z):
        d = uv[-1] - uv[0]
        length = float(np.hypot(*d))
        if length < MIN_LENGTH_PX:
            continue
        normal = np.array([-d[1], d[0]]) / length
        clear = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), True) < -CLEARANCE_PX for u, v in uv])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        keep = clear & inside
        if keep.sum() < MIN_SAMPLES:
            continue
        p = uv[keep]
        offset = np.maximum(MIN_OFFSET_PX, OFFSET_DIAMETERS * focal_px * 2 * ANTENNA_RADIUS / z[keep])[:, None]
        on, left, right = _sample(image, p), _sample(image, p + offset * normal), _sample(image, p - offset * normal)
        # A ridge, brighter or darker than both sides; 0 on a step (an edge of the body, the
        # Earth's limb or its clouds, which a turned pose's segments may run along).
        ridge = np.maximum(np.maximum(on - np.maximum(left, right), np.minimum(left, right) - on), 0.0)
        scores.append(float(ridge.mean()))
    return float(np.mean(scores)) if scores else float("nan")


def turn_contrasts(
    load_image: Callable[[int], np.ndarray],
    q: Float[np.ndarray, "b 4"],
    t: Float[np.ndarray, "b 3"],
    points3d: Float[np.ndarray, "n 3"],
    camera: Camera,
    skip: Bool[np.ndarray, "b"] | None = None,
) -> tuple[Float[np.ndarray, "b 4 4"], Float[np.ndarray, "b 4 3"], Float[np.ndarray, "b 4"]]:
    """(q_k, t_k, contrast): each pose's quarter turns and their antenna contrasts in image j =
    ``load_image(j)`` (NaN rows for non-finite poses and ``skip``, whose images are not read)."""
    qk, tk = quarter_turns(q, t, points3d)
    b = len(qk)
    X = np.concatenate([antenna_points(points3d).reshape(-1, 3), np.asarray(points3d)[_CORNERS]])
    Xb = jnp.broadcast_to(jnp.asarray(X), (b * TURNS,) + X.shape)
    qf, tf = jnp.asarray(qk.reshape(-1, 4)), jnp.asarray(tk.reshape(-1, 3))
    uv = np.asarray(project(qf, tf, Xb, camera)).reshape(b, TURNS, len(X), 2)
    z = np.asarray(depth(qf, tf, Xb)).reshape(b, TURNS, len(X))
    n_ant = 3 * SAMPLES
    focal = float(camera.K[0, 0])
    contrast = np.full((b, TURNS), np.nan)
    finite = np.all(np.isfinite(qk), axis=(1, 2)) & np.all(np.isfinite(tk), axis=(1, 2))
    if skip is not None:
        finite &= ~np.asarray(skip, bool)
    for j in np.flatnonzero(finite):
        image = np.asarray(load_image(int(j)), np.float32)
        for k in range(TURNS):
            contrast[j, k] = antenna_contrast(image, uv[j, k, :n_ant].reshape(3, SAMPLES, 2),
                                              z[j, k, :n_ant].reshape(3, SAMPLES), uv[j, k, n_ant:], focal)
    return qk, tk, contrast


def choose_turns(
    contrast: Float[np.ndarray, "b 4"], ratio: float
) -> Int[np.ndarray, "b"]:
    """The turn each pose takes: the turn of highest contrast where that is at least ``ratio``
    times the unturned pose's (finite both), else 0."""
    other = np.where(np.isfinite(contrast[:, 1:]), contrast[:, 1:], -np.inf)
    best = 1 + np.argmax(other, axis=1)
    top = np.take_along_axis(other, (best - 1)[:, None], axis=1)[:, 0]
    own = contrast[:, 0]
    return np.where(np.isfinite(own) & np.isfinite(top) & (top >= ratio * own), best, 0)


def turn_check(
    load_image: Callable[[int], np.ndarray],
    q: Float[np.ndarray, "b 4"],
    t: Float[np.ndarray, "b 3"],
    points3d: Float[np.ndarray, "n 3"],
    camera: Camera,
    ratio: float,
    skip: Bool[np.ndarray, "b"] | None = None,
) -> tuple[Float[np.ndarray, "b 4"], Float[np.ndarray, "b 3"], Int[np.ndarray, "b"], Float[np.ndarray, "b 4"]]:
    """(q, t, turn, contrast): ``pose.turn_check_ratio``. Each pose replaced by its quarter
    turn about the body z axis (``turn`` k: k x 90 degrees) where ``choose_turns`` picks one;
    ``ratio`` 0: off (nothing read, turn 0, contrast NaN)."""
    q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
    if not ratio:
        return q, t, np.zeros(len(q), int), np.full((len(q), TURNS), np.nan)
    qk, tk, contrast = turn_contrasts(load_image, q, t, points3d, camera, skip)
    turn = choose_turns(contrast, ratio)
    rows = np.arange(len(q))
    return np.where((turn > 0)[:, None], qk[rows, turn], q), np.where((turn > 0)[:, None], tk[rows, turn], t), turn, contrast
