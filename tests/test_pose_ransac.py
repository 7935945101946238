"""RANSAC PnP initialisation and its fallbacks."""

import numpy as np
import pytest

from experiments.bench_refine import SPEED_K, make_fold
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.ransac import EPNP, FAILED, RANSAC_ALL, RANSAC_CONFIDENT, ransac_pnp


def _errors(init, fold):
    rot = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(init.q * fold["q_gt"], 1)), 0, 1)))
    return rot, np.linalg.norm(init.t - fold["t_gt"], axis=1) / np.linalg.norm(fold["t_gt"], axis=1)


def test_ransac_recovers_poses_despite_outliers():
    fold = make_fold(20, seed=5, outlier_rate=0.1)
    init = ransac_pnp(fold["points2d"], TANGO_LANDMARKS, SPEED_K, None, fold["confidence"])
    assert init.success.all() and (init.stage == RANSAC_CONFIDENT).all()
    rot, rel_t = _errors(init, fold)
    assert np.median(rot) < 1.0 and np.median(rel_t) < 0.05


@pytest.mark.parametrize(
    "case, stage",
    [("unconfident", RANSAC_ALL), ("tight_threshold", EPNP), ("three_points", FAILED)],
)
def test_fallbacks(case, stage):
    fold = make_fold(3, seed=6, outlier_rate=0.0)
    z, conf, cfg = fold["points2d"].copy(), fold["confidence"].copy(), RefineConfig()
    if case == "unconfident":
        conf[:] = 0.1
    elif case == "tight_threshold":  # no 4-point sample agrees to 1e-9 px with noisy points
        cfg = RefineConfig(ransac_reproj_px=1e-9, ransac_iterations=50)
    else:
        z[:, 3:] = np.nan
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, conf, cfg)
    assert (init.stage == stage).all()
    assert init.success.all() == (stage != FAILED)
    assert np.all(np.isfinite(init.q)) and np.all(np.isfinite(init.t))
    if stage == EPNP:
        rot, rel_t = _errors(init, fold)
        assert rot.max() < 2.0 and rel_t.max() < 0.1


def test_bad_shapes_are_named():
    with pytest.raises(JaxposeInputError, match="points2d"):
        ransac_pnp(np.zeros((2, 11, 3)), TANGO_LANDMARKS, SPEED_K)
