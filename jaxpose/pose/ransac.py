"""Initial poses by RANSAC PnP with a distance prior, landmark candidates and a validity flag.

Per image (NumPy, vectorised over the images of a block and the hypotheses of a round):
points are undistorted once, then everything is pinhole. A hypothesis is a minimal set of 3
landmarks with one candidate position each; P3P (jaxpose.pose.p3p) gives up to 4 poses;
a pose whose body origin's depth t_z is outside the image's range (the prior) is discarded;
the others are scored by MSAC (truncated quadratic at ransac_reproj_px, each landmark
counting its best candidate). The hypotheses are all minimal sets in an order fixed by
``config.ransac_seed`` (sets of more candidates 0 first), at most ``ransac_iterations``,
drawn in rounds until an all-inlier set has been drawn with probability
``ransac_confidence`` (as if drawn uniformly; among the sets of candidates 0 while those
are drawn, so that more candidates cost more only where the decoder's points do not
suffice) or every usable landmark is an inlier. The best pose is refined on its
inliers (OpenCV's iterative PnP from it) and re-checked. Stages, as the authors: RANSAC over
the confident candidates (confidence > conf_threshold), else over all finite ones, else
EPnP over all finite landmarks (candidate 0).

A pose is ``valid`` when it passes jaxpose.pose.validity's checks (RefineConfig.valid_*,
the same criteria as SA-LMPE's) on its inliers and its t_z lies within the range (EPnP's
pose: on all the points it was fitted to, and at least valid_min_points of them within
ransac_reproj_px). A stage
whose pose is invalid only for too few inliers or a large RMS keeps that pose (valid=False)
if no stage gives a valid one; where none gives even that (degenerate input: coincident or
collinear points, < 4 inliers, a pose out of range or behind the camera, no finite pose),
the image gets the failure pose: identity, t at the range's geometric middle on the ray through
the median of its finite landmarks (the optical axis if none), stage FAILED.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import cv2
import numpy as np
from jaxtyping import Float

from jaxpose.errors import JaxposeInputError
from jaxpose.pose.validity import validity_checks
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.depth_prior import depth_rows_ok
from jaxpose.pose.p3p import p3p

# Stage that produced each pose (PnPInit.stage).
RANSAC_CONFIDENT, RANSAC_ALL, EPNP, FAILED = 0, 1, 2, -1
# Hypotheses per image per round (the adaptive stop is checked between rounds), and images
# per vectorised block (bounds the memory of a round: block x round x 4 x N x C floats).
_ROUND = 8
_BLOCK = 512
# The enumeration of minimal sets, C(N, 3) * C^3 rows, is built whole.
_MAX_MINIMAL_SETS = 2_000_000
_SOFT_CHECKS = ("points", "rms", "consensus")


class PnPInit(NamedTuple):
    q: np.ndarray  # (B, 4) scalar-first body -> camera; identity where FAILED
    t: np.ndarray  # (B, 3) metres; the failure translation (module docstring) where FAILED
    valid: np.ndarray  # (B,) bool, see the module docstring
    stage: np.ndarray  # (B,) int, see RANSAC_CONFIDENT ... FAILED
    inliers: np.ndarray  # (B, N) bool: the landmarks the pose was fitted to and judged on
    choice: np.ndarray  # (B, N) int: the candidate each inlier uses; 0 for the others
    points2d: np.ndarray  # (B, N, 2) pixels: the chosen candidates (candidate 0 for outliers)

    @property
    def success(self) -> np.ndarray:
        """The former name of ``valid`` (kept for callers)."""
        return self.valid

    def refinement_points(self, config: RefineConfig) -> np.ndarray:
        """(B, N, 2) SA-LMPE's landmarks from these poses: the chosen candidates; with
        ``config.refine_from_inliers``, NaN (excluded) outside the consensus set of each
        valid pose."""
        if not config.refine_from_inliers:
            return self.points2d
        return np.where((self.valid[:, None] & ~self.inliers)[..., None], np.nan, self.points2d)


def _rotvec_to_quat(rvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rvec))
    axis = rvec / angle if angle > 0 else np.zeros(3)
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    return q if q[0] >= 0 else -q


# --- inputs -------------------------------------------------------------------------------


def _check_camera(K, dist) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise JaxposeInputError(f"ransac_pnp: K must be a finite 3 x 3 camera matrix with fx, fy > 0, got {K.tolist()}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise JaxposeInputError(f"ransac_pnp: K must be upper triangular with last row (0, 0, 1), got {K.tolist()}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise JaxposeInputError(f"ransac_pnp: dist must be 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {dist.tolist()}")
    return K, dist


def _candidates(points2d, points3d, confidence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points2d as (B, N, C, 2), points3d (N, 3), confidence (B, N, C)."""
    z = np.asarray(points2d, dtype=np.float64)
    X = np.asarray(points3d, dtype=np.float64)
    if z.ndim == 3:
        z = z[:, :, None, :]
    if z.ndim != 4 or z.shape[-1] != 2 or X.shape != (z.shape[1], 3):
        raise JaxposeInputError(
            "ransac_pnp: points2d must be (B, N, 2) or (B, N, C, 2) candidates and points3d (N, 3), "
            f"got {np.shape(points2d)} and {X.shape}"
        )
    B, N, C, _ = z.shape
    if math.comb(N, 3) * C**3 > _MAX_MINIMAL_SETS:
        raise JaxposeInputError(f"ransac_pnp: {N} landmarks x {C} candidates give more than {_MAX_MINIMAL_SETS} minimal sets")
    if confidence is None:
        conf = np.ones((B, N, C))
    else:
        conf = np.asarray(confidence, dtype=np.float64)
        if conf.shape == (B, N):
            conf = np.broadcast_to(conf[:, :, None], (B, N, C))
        if conf.shape != (B, N, C):
            raise JaxposeInputError(f"ransac_pnp: confidence must be (B, N) or (B, N, C) = {(B, N, C)}, got {conf.shape}")
    return z, X, conf


def _undistort(z: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Ideal pinhole pixels of (possibly distorted) pixels, NaN kept; once per call."""
    if not np.any(dist):
        return z
    flat = z.reshape(-1, 2)
    ok = np.all(np.isfinite(flat), -1)
    out = np.full_like(flat, np.nan)
    if ok.any():
        out[ok] = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    return out.reshape(z.shape)


def _depth_ranges(B: int, depth_range, config: RefineConfig) -> np.ndarray:
    """(B, 2) t_z range: the configured absolute range, narrowed by the per-image one
    (rows of NaN: no per-image prior)."""
    lo, hi = (0.0, np.inf) if config.ransac_depth_range_m is None else config.ransac_depth_range_m
    out = np.tile(np.array([lo, hi], dtype=np.float64), (B, 1))
    if depth_range is None:
        return out
    prior = np.asarray(depth_range, dtype=np.float64)
    if prior.shape != (B, 2):
        raise JaxposeInputError(f"ransac_pnp: depth_range must be (B, 2) = {(B, 2)} (min, max t_z), got {prior.shape}")
    known = ~np.any(np.isnan(prior), -1)
    rows = np.flatnonzero(known & ~depth_rows_ok(prior))
    if rows.size:
        raise JaxposeInputError(f"ransac_pnp: depth_range rows {rows[:5].tolist()} are not 0 <= min <= max")
    out[known, 0] = np.maximum(out[known, 0], prior[known, 0])
    out[known, 1] = np.minimum(out[known, 1], prior[known, 1])
    return out


def _failure_translation(ranges: np.ndarray, z: np.ndarray, K: np.ndarray, config: RefineConfig) -> np.ndarray:
    """(B, 3): depth at the range's geometric middle (depth ranges span decades), within the
    valid depths, on the ray through the median of each image's finite points z (B, N, 2):
    wherever the landmarks are mixed up, their median is near the object (clipped to an image's
    width beyond the frame)."""
    lo = np.clip(ranges[:, 0], config.valid_min_depth_m, config.valid_max_depth_m)
    hi = np.clip(ranges[:, 1], config.valid_min_depth_m, config.valid_max_depth_m)
    depth = np.sqrt(lo * np.maximum(hi, lo))
    centre = np.tile(K[:2, 2], (len(z), 1))
    seen = np.all(np.isfinite(z), -1).any(-1)
    if seen.any():  # each seen row has a finite point: nanmedian never meets an all-NaN column
        centre[seen] = np.nanmedian(np.where(np.isfinite(z[seen]), z[seen], np.nan), axis=1)
    # Within an image's width of the frame (the principal point is near its middle): points
    # of 1e30 px give no sane ray.
    centre = np.clip(centre, -K[:2, 2], 3 * K[:2, 2])
    rays = np.linalg.solve(K, np.concatenate([centre, np.ones((len(z), 1))], axis=1).T).T
    return depth[:, None] * rays / rays[:, 2:]


# --- hypotheses and scores ----------------------------------------------------------------


def _minimal_sets(X: np.ndarray, C: int) -> tuple[np.ndarray, np.ndarray]:
    """Every minimal set: landmark triples (H, 3) whose 3D points are not collinear, times
    every choice of candidates (H, 3), in a fixed order."""
    triples = np.array(list(itertools.combinations(range(len(X)), 3)), dtype=np.int64).reshape(-1, 3)
    finite = X[np.all(np.isfinite(X), -1)]
    scale = np.max(np.linalg.norm(finite - finite.mean(0), axis=-1), initial=0.0) if len(finite) else 0.0
    with np.errstate(invalid="ignore"):
        area = np.linalg.norm(np.cross(X[triples[:, 1]] - X[triples[:, 0]], X[triples[:, 2]] - X[triples[:, 0]]), axis=-1)
    triples = triples[area > 1e-9 * max(scale, 1e-150) ** 2]  # NaN (a non-finite landmark) fails too
    picks = np.array(list(itertools.product(range(C), repeat=3)), dtype=np.int64)
    lm = np.repeat(triples, len(picks), axis=0)
    cand = np.tile(picks, (len(triples), 1))
    return lm, cand


def _bearings(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit rays of ideal pixels (..., 2)."""
    y = (z[..., 1] - K[1, 2]) / K[1, 1]
    x = (z[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    ray = np.stack([x, y, np.ones_like(x)], -1)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def _project(R, t, X, K) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (..., N, 3) and ideal pixels (..., N, 2) of body points X (N, 3)
    under poses R (..., 3, 3), t (..., 3)."""
    P = np.matmul(X, np.swapaxes(R, -1, -2)) + t[..., None, :]
    with np.errstate(all="ignore"):
        x, y = P[..., 0] / P[..., 2], P[..., 1] / P[..., 2]
        uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], -1)
    return P, uv


def _residuals_sq(R, t, X, zc, usable, K) -> np.ndarray:
    """Squared reprojection errors (..., N, C) of every candidate under poses R (..., 3, 3),
    t (..., 3); inf for unusable candidates and points behind the camera. zc (..., N, C, 2)."""
    P, uv = _project(R, t, X, K)
    with np.errstate(all="ignore"):
        e2 = np.sum((uv[..., None, :] - zc) ** 2, -1)
    ok = usable & (P[..., 2] > 0)[..., None] & np.isfinite(e2)
    return np.where(ok, e2, np.inf)


def _msac(e2: np.ndarray, thr2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cost, inlier count, best candidate per landmark) of squared errors (..., N, C)."""
    best = np.min(e2, -1)
    cost = np.sum(np.minimum(best, thr2), -1)
    return cost, np.sum(best < thr2, -1), np.argmin(e2, -1)


def _search(zc, usable, X, K, ranges, sets, config: RefineConfig):
    """Best hypothesis of a block: (R, t, found) per image. zc (b, N, C, 2) ideal pixels,
    usable (b, N, C), ranges (b, 2)."""
    lm, cand = sets
    b = len(zc)
    thr2 = config.ransac_reproj_px**2
    ok_sets = np.all(usable[:, lm, cand], -1)  # (b, H)
    # Seeded order, the sets of more decoder points (candidate 0) first: with a real decoder
    # candidate 0 is the top peak, so the early sets are the likely ones.
    rank = np.empty(len(lm), np.int64)
    rank[np.random.default_rng(config.ransac_seed).permutation(len(lm))] = np.arange(len(lm))
    order = np.argsort(np.count_nonzero(cand, -1) * len(lm) + rank, kind="stable")
    # Per image: its usable sets, in the seeded order.
    ranked = order[np.argsort(~ok_sets[:, order], axis=1, kind="stable")[:, : config.ransac_iterations]]
    n_sets = np.minimum(ok_sets.sum(1), config.ransac_iterations)
    n_total = ok_sets.sum(1)
    n_landmarks = np.sum(np.any(usable, -1), -1)
    n_plain = np.sum(ok_sets & ~np.any(cand, -1), 1)  # usable sets of candidates 0 only: drawn first
    best_cost = np.full(b, np.inf)
    best_R, best_t = np.tile(np.eye(3), (b, 1, 1)), np.zeros((b, 3))
    best_inliers, best_plain = np.zeros(b, np.int64), np.zeros(b, np.int64)
    active = n_sets > 0
    done = 0
    while active.any() and done < ranked.shape[1]:
        idx = np.nonzero(active)[0]
        cols = np.arange(done, min(done + _ROUND, ranked.shape[1]))
        h = ranked[idx][:, cols]  # (a, r)
        live = cols[None, :] < n_sets[idx, None]
        L, Cd = lm[h], cand[h]  # (a, r, 3)
        z3 = zc[idx[:, None, None], L, Cd]  # (a, r, 3, 2)
        R, t, ok = p3p(_bearings(z3, K), X[L])  # (a, r, 4, ...)
        tz = t[..., 2]
        lo, hi = ranges[idx, 0][:, None, None], ranges[idx, 1][:, None, None]
        ok &= live[..., None] & (tz >= lo) & (tz <= hi)
        e2 = _residuals_sq(R, t, X, zc[idx][:, None, None], usable[idx][:, None, None], K)
        cost, n_in, pick = _msac(e2, thr2)
        n_in0 = np.sum((np.min(e2, -1) < thr2) & (pick == 0), -1) if e2.shape[-1] > 1 else n_in
        cost = np.where(ok, cost, np.inf).reshape(len(idx), -1)
        k = np.argmin(cost, 1)
        c = cost[np.arange(len(idx)), k]
        better = c < best_cost[idx]
        upd = idx[better]
        best_cost[upd] = c[better]
        best_R[upd] = R.reshape(len(idx), -1, 3, 3)[better, k[better]]
        best_t[upd] = t.reshape(len(idx), -1, 3)[better, k[better]]
        best_inliers[upd] = n_in.reshape(len(idx), -1)[better, k[better]]
        best_plain[upd] = n_in0.reshape(len(idx), -1)[better, k[better]]
        done = cols[-1] + 1
        # Adaptive stop: the chance that a random usable set is all-inlier (with the right
        # candidates) is about C(inliers, 3) / (usable sets); while the sets of candidates 0
        # are drawn (first), among those: C(inliers at candidate 0, 3) / (such sets).
        plain = done <= n_plain[idx]
        good = np.where(plain, best_plain[idx], best_inliers[idx])
        p_good = np.array([math.comb(int(n), 3) for n in good]) / np.maximum(np.where(plain, n_plain[idx], n_total[idx]), 1)
        with np.errstate(divide="ignore"):
            needed = np.log(1 - config.ransac_confidence) / np.log1p(-np.clip(p_good, 0.0, 1.0))
        needed = np.where(p_good >= 1, 1.0, np.where(p_good > 0, needed, np.inf))
        # A pose under which every usable landmark is an inlier cannot be beaten on inliers.
        active[idx] = (done < n_sets[idx]) & (done < needed) & (best_inliers[idx] < n_landmarks[idx])
    return best_R, best_t, np.isfinite(best_cost)


# --- refinement and checks ----------------------------------------------------------------


def _refine(R, t, X, zc, usable, K, config: RefineConfig):
    """One image: OpenCV's iterative PnP from (R, t) on its inliers, kept if its MSAC cost
    is no worse. Returns (rvec, tvec)."""
    thr2 = config.ransac_reproj_px**2
    rvec = cv2.Rodrigues(R)[0]
    tvec = t.reshape(3, 1).copy()
    e2 = _residuals_sq(R, t, X, zc, usable, K)
    cost, n_in, pick = _msac(e2, thr2)
    inl = np.min(e2, -1) < thr2
    if n_in < 4:
        return rvec, tvec
    z_in = zc[np.arange(len(X)), pick][inl]
    try:
        ok, r2, t2 = cv2.solvePnP(X[inl], z_in, K, None, rvec.copy(), tvec.copy(), True, cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return rvec, tvec
    if not (ok and np.all(np.isfinite(r2)) and np.all(np.isfinite(t2))):
        return rvec, tvec
    cost2, _, _ = _msac(_residuals_sq(cv2.Rodrigues(r2)[0], t2.ravel(), X, zc, usable, K), thr2)
    return (r2, t2) if cost2 <= cost else (rvec, tvec)


def _judge(rvec, tvec, X, zc, usable, K, depth_range, config: RefineConfig, kept=None):
    """(checks, inliers, choice) of one image's pose. ``kept`` the landmarks it was fitted
    to (EPnP: all), else its inliers (best candidate within ransac_reproj_px)."""
    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    t = np.asarray(tvec, dtype=np.float64).ravel()
    e2 = _residuals_sq(R, t, X, zc, usable, K)
    fitted_to_all = kept is not None
    if fitted_to_all:
        pick = np.zeros(len(X), np.int64)
    else:
        pick, kept = np.argmin(e2, -1), np.min(e2, -1) < config.ransac_reproj_px**2
    z = zc[np.arange(len(X)), pick]
    P, uv = _project(R, t, X, K)
    with np.errstate(all="ignore"):
        checks = validity_checks(P, t, z - uv, z, K, kept, config)
    checks["range"] = bool(depth_range[0] <= t[2] <= depth_range[1])
    if fitted_to_all:
        # A least-squares pose of all points: usable only if as many of them agree with it
        # within ransac_reproj_px as a RANSAC pose needs inliers (the RMS alone says little
        # for a satellite a few dozen pixels wide).
        checks["consensus"] = bool(np.sum(np.min(e2, -1) < config.ransac_reproj_px**2) >= config.valid_min_points)
    checks["inliers"] = bool(np.sum(kept & np.all(np.isfinite(z - uv), -1)) >= 4)
    return {k: bool(v) for k, v in checks.items()}, kept, np.where(kept, pick, 0)


def _epnp(X, zc, usable, K):
    """EPnP over the landmarks with a usable candidate 0, or None."""
    fin = usable[:, 0]
    if fin.sum() < 4:
        return None
    try:
        ok, rvec, tvec = cv2.solvePnP(X[fin], zc[fin, 0], K, None, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    return (rvec, tvec, fin) if ok else None


def ransac_pnp(
    points2d: Float[np.ndarray, "b n 2"] | Float[np.ndarray, "b n c 2"],
    points3d: Float[np.ndarray, "n 3"],
    K: Float[np.ndarray, "3 3"],
    dist: Float[np.ndarray, " k"] | None = None,
    confidence: Float[np.ndarray, "b n"] | Float[np.ndarray, "b n c"] | None = None,
    config: RefineConfig = RefineConfig(),
    depth_range: Float[np.ndarray, "b 2"] | None = None,
) -> PnPInit:
    """Initial poses of a batch (module docstring): points2d (B, N, 2) pixels, or (B, N, C, 2)
    with C candidate positions per landmark (candidate 0 the decoder's point, NaN where none);
    points3d (N, 3) metres; confidence (B, N) or (B, N, C) (all 1 if None); depth_range
    (B, 2) metres, the (min, max) of the body origin's depth t_z per image (NaN rows: none),
    within config.ransac_depth_range_m. Each image's result depends only on its own inputs
    and ``config``."""
    K, dist = _check_camera(K, dist)
    z_raw, X, conf = _candidates(points2d, points3d, confidence)
    B, N, C, _ = z_raw.shape
    ranges = _depth_ranges(B, depth_range, config)
    zc = _undistort(z_raw, K, dist)
    finite = np.all(np.isfinite(zc), -1) & np.all(np.isfinite(X), -1)[None, :, None]
    usable_by_stage = (finite & (conf > config.conf_threshold), finite)
    Xf = np.where(np.isfinite(X), X, 0.0)
    sets = _minimal_sets(X, C)

    q = np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))
    t = _failure_translation(ranges, zc[:, :, 0], K, config)
    valid = np.zeros(B, bool)
    stage = np.full(B, FAILED)
    inliers = np.zeros((B, N), bool)
    choice = np.zeros((B, N), np.int64)
    fallback: dict[int, tuple] = {}  # image -> the first stage's pose that is invalid only softly

    def take(bi, st, rvec, tvec, checks, kept, pick):
        hard = all(v for k, v in checks.items() if k not in _SOFT_CHECKS)
        if hard and all(checks.get(k, True) for k in _SOFT_CHECKS):
            q[bi], t[bi], valid[bi], stage[bi] = _rotvec_to_quat(np.ravel(rvec)), np.ravel(tvec), True, st
            inliers[bi], choice[bi] = kept, pick
        elif hard and bi not in fallback:
            fallback[bi] = (st, rvec, tvec, kept, pick)

    todo = np.arange(B)
    for st, usable in zip((RANSAC_CONFIDENT, RANSAC_ALL), usable_by_stage):
        if st == RANSAC_ALL:
            # Images whose confident set is all their finite set would repeat stage 0.
            todo = todo[np.any(usable_by_stage[0][todo] != usable[todo], axis=(1, 2))]
        for start in range(0, len(todo), _BLOCK):
            blk = todo[start : start + _BLOCK]
            R, tt, found = _search(zc[blk], usable[blk], Xf, K, ranges[blk], sets, config)
            for j, bi in enumerate(blk):
                if not found[j]:
                    continue
                rvec, tvec = _refine(R[j], tt[j], Xf, zc[bi], usable[bi], K, config)
                take(bi, st, rvec, tvec, *_judge(rvec, tvec, Xf, zc[bi], usable[bi], K, ranges[bi], config))
        todo = np.nonzero(~valid)[0]
    for bi in np.nonzero(~valid)[0]:
        pose = _epnp(Xf, zc[bi], usable_by_stage[1][bi], K)
        if pose is not None:
            rvec, tvec, fin = pose
            take(bi, EPNP, rvec, tvec, *_judge(rvec, tvec, Xf, zc[bi], usable_by_stage[1][bi], K, ranges[bi], config, fin))
    for bi, (st, rvec, tvec, kept, pick) in fallback.items():
        if not valid[bi]:
            q[bi], t[bi], stage[bi], inliers[bi], choice[bi] = _rotvec_to_quat(np.ravel(rvec)), np.ravel(tvec), st, kept, pick
    chosen = np.take_along_axis(z_raw, choice[:, :, None, None], axis=2)[:, :, 0]
    return PnPInit(q=q, t=t, valid=valid, stage=stage, inliers=inliers, choice=choice, points2d=chosen)
