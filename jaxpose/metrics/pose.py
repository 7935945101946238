"""Pose scores: the paper's E_R, E_T and the Kelvins (KPEC) S_R, S_T, S.

All take batched poses in the SPEED convention, (q scalar-first body -> camera, t metres),
are jit/grad-safe, and return one value per image.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import rotation_angle_between

# SPEC2021 zeroes errors below the precision of its ground truth.
SPEC2021_T_THRESHOLD = 2.173e-3
SPEC2021_Q_THRESHOLD_DEG = 0.169


def rotation_error_rad(q_gt: Float[Array, "*b 4"], q: Float[Array, "*b 4"]) -> Float[Array, "*b"]:
    """S_R = 2 arccos |<q, q_gt>| (radians); identical to the paper's E_R = 2 arccos |z|,
    z the real part of q_gt * conj(q), which equals the dot product."""
    return rotation_angle_between(q_gt, q)


def rotation_error_deg(q_gt: Float[Array, "*b 4"], q: Float[Array, "*b 4"]) -> Float[Array, "*b"]:
    """The paper's E_R in degrees."""
    return jnp.degrees(rotation_error_rad(q_gt, q))


def _safe_norm(x: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    n_sq = jnp.sum(x * x, axis=-1)
    pos = n_sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n_sq, 1.0)), 0.0)


def translation_error(t_gt: Float[Array, "*b 3"], t: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    """E_T = ||t_gt - t|| in metres."""
    return _safe_norm(t_gt - t)


def translation_score(t_gt: Float[Array, "*b 3"], t: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    """S_T = ||t_gt - t|| / ||t_gt||."""
    return translation_error(t_gt, t) / _safe_norm(t_gt)


def kpec_score(q_gt, t_gt, q, t) -> Float[Array, "*b"]:
    """Per-image KPEC score S_R + S_T; the challenge score is its mean."""
    return rotation_error_rad(q_gt, q) + translation_score(t_gt, t)


def spec2021_score(q_gt, t_gt, q, t) -> Float[Array, "*b"]:
    """Per-image SPEC2021 score: S_T below 2.173e-3 and S_R below 0.169 deg count as zero."""
    s_r = rotation_error_rad(q_gt, q)
    s_t = translation_score(t_gt, t)
    s_r = jnp.where(s_r < jnp.radians(SPEC2021_Q_THRESHOLD_DEG), 0.0, s_r)
    s_t = jnp.where(s_t < SPEC2021_T_THRESHOLD, 0.0, s_t)
    return s_r + s_t


def pose_report(q_gt, t_gt, q, t) -> dict:
    """Every pose score over a set of images, as plain floats (means, medians, per-axis).

    The keys are the ones the reports and the scorer print: the means S, S_R, S_T,
    S_spec2021 (the challenge scores) and their ``_median``s, E_R_deg_mean/median,
    E_T_m_mean/median, t_abs_m_mean/median (per axis x, y, z).
    """
    q_gt, t_gt, q, t = (np.asarray(a, dtype=np.float64) for a in (q_gt, t_gt, q, t))
    if len(q_gt) == 0:  # every mean and median would be NaN
        raise JaxposeInputError("pose_report: no images to score")
    s_r = np.asarray(rotation_error_rad(q_gt, q))
    s_t = np.asarray(translation_score(t_gt, t))
    e_r = np.degrees(s_r)
    e_t = np.asarray(translation_error(t_gt, t))
    t_abs = np.abs(t_gt - t)
    s_spec = np.asarray(spec2021_score(q_gt, t_gt, q, t))
    return {
        "n_images": int(q_gt.shape[0]),
        "S": float(np.mean(s_r + s_t)),
        "S_R": float(np.mean(s_r)),
        "S_T": float(np.mean(s_t)),
        "S_spec2021": float(np.mean(s_spec)),
        "S_median": float(np.median(s_r + s_t)),
        "S_R_median": float(np.median(s_r)),
        "S_T_median": float(np.median(s_t)),
        "S_spec2021_median": float(np.median(s_spec)),
        "E_R_deg_mean": float(np.mean(e_r)),
        "E_R_deg_median": float(np.median(e_r)),
        "E_T_m_mean": float(np.mean(e_t)),
        "E_T_m_median": float(np.median(e_t)),
        "t_abs_m_mean": np.mean(t_abs, axis=0).tolist(),
        "t_abs_m_median": np.median(t_abs, axis=0).tolist(),
    }
