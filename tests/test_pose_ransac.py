"""RANSAC PnP initialisation: P3P, the distance prior, candidates, validity and its fallbacks."""

import itertools

import cv2
import numpy as np
import pytest

from experiments.bench_refine import SPEED_K, make_fold
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.geometry.host import project_np, quat_to_rotmat_np
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.depth_prior import box_depth_range, model_extents
from jaxpose.pose.p3p import p3p
from jaxpose.pose.ransac import EPNP, FAILED, RANSAC_ALL, RANSAC_CONFIDENT, ransac_pnp

QUICK = Camera.speed().scaled(0.25)  # the quick set's 480 x 300 camera


def _errors(init, fold):
    rot = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(init.q * fold["q_gt"], 1)), 0, 1)))
    return rot, np.linalg.norm(init.t - fold["t_gt"], axis=1) / np.linalg.norm(fold["t_gt"], axis=1)


def _random_poses(rng, n, depth=(3.0, 50.0), K=SPEED_K, size=(1920, 1200)):
    """Uniform attitudes, depth uniform in ``depth``, body origin anywhere in the frame's
    middle 80%."""
    q = rng.normal(size=(n, 4))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * np.sign(q[:, :1])
    z = rng.uniform(*depth, n)
    u, v = rng.uniform(0.1, 0.9, n) * size[0], rng.uniform(0.1, 0.9, n) * size[1]
    return q, np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def _boxes(uv, margin=0.1, size=None):
    """landmarks.landmark_boxes in NumPy (grown by margin per side, clipped)."""
    lo, hi = uv.min(-2), uv.max(-2)
    pad = margin * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if size is not None:
        limit = np.array(size, dtype=np.float64) - 0.5
        lo, hi = np.clip(lo, -0.5, limit), np.clip(hi, -0.5, limit)
    return np.concatenate([lo, hi], -1)


# --- P3P ----------------------------------------------------------------------------------


@pytest.mark.parametrize("depth", [3.0, 10.0, 50.0])
def test_p3p_recovers_known_poses_exactly(depth):
    rng = np.random.default_rng(int(depth))
    triples = np.array(list(itertools.combinations(range(11), 3)))
    n = 300
    X = TANGO_LANDMARKS[triples[rng.integers(0, len(triples), n)]]
    q, t = _random_poses(rng, n, (depth, depth))
    R = quat_to_rotmat_np(q)
    P = np.einsum("hij,hkj->hki", R, X) + t[:, None]
    Rs, ts, ok = p3p(P / np.linalg.norm(P, axis=-1, keepdims=True), X)
    err = np.linalg.norm(Rs - R[:, None], axis=(-1, -2)) + np.linalg.norm(ts - t[:, None], axis=-1) / depth
    best = np.where(ok, err, np.inf).min(1)
    # Noise-free: the true pose is one of the (up to 4) solutions to 1e-8, but for rare
    # near-double roots of the quartic, ill-conditioned in its monomial coefficients when the
    # rays are nearly parallel (20000 random Tango triples: 0.005% / 0.01% / 0.25% miss 1e-8
    # at 3 / 10 / 50 m, 0.08% miss 1e-2 at 50 m). A RANSAC hypothesis lost that way is one of
    # many that give the pose.
    assert np.mean(best < 1e-8) >= 0.99 and np.mean(best < 1e-2) >= 0.99
    # Every solution maps the three points onto their rays, in front of the camera.
    Pc = np.einsum("hsij,hkj->hski", Rs, X) + ts[:, :, None]
    rays = P / np.linalg.norm(P, axis=-1, keepdims=True)
    along = np.sum(Pc * rays[:, None], -1)
    assert np.all(np.where(ok[..., None], along, 1.0) > 0)
    off = np.linalg.norm(Pc - along[..., None] * rays[:, None], axis=-1)
    assert np.max(np.where(ok[..., None], off, 0.0)) < 1e-6


def test_p3p_agrees_with_opencv():
    rng = np.random.default_rng(3)
    for _ in range(20):
        idx = rng.choice(11, 3, replace=False)
        q, t = _random_poses(rng, 1, (5.0, 30.0))
        uv = project_np(q[0], t[0], TANGO_LANDMARKS[idx], SPEED_K)
        n, rvecs, tvecs = cv2.solveP3P(TANGO_LANDMARKS[idx], uv, SPEED_K, None, flags=cv2.SOLVEPNP_P3P)
        P = np.c_[(uv - SPEED_K[:2, 2]) / np.diag(SPEED_K)[:2], np.ones(3)]
        Rs, ts, ok = p3p(P / np.linalg.norm(P, axis=-1, keepdims=True), TANGO_LANDMARKS[idx])
        assert n >= 1
        for rvec, tvec in zip(rvecs, tvecs):
            d = np.linalg.norm(Rs - cv2.Rodrigues(rvec)[0], axis=(1, 2)) + np.linalg.norm(ts - tvec.ravel(), axis=1)
            assert np.min(np.where(ok, d, np.inf)) < 1e-5


# --- poses from correspondences -----------------------------------------------------------


def test_ransac_recovers_poses_despite_outliers():
    fold = make_fold(20, seed=5, outlier_rate=0.1)
    init = ransac_pnp(fold["points2d"], TANGO_LANDMARKS, SPEED_K, None, fold["confidence"])
    assert init.valid.all() and (init.stage == RANSAC_CONFIDENT).all()
    assert init.success is init.valid  # the former name
    rot, rel_t = _errors(init, fold)
    assert np.median(rot) < 1.0 and np.median(rel_t) < 0.05
    # The gross outliers (20-150 px off) are not inliers.
    assert not np.any(init.inliers & fold["outlier"])
    assert np.array_equal(init.points2d, fold["points2d"]) and not init.choice.any()


@pytest.mark.parametrize(
    "case, stage, valid",
    [("unconfident", RANSAC_ALL, True), ("tight_threshold", EPNP, False), ("three_points", FAILED, False)],
)
def test_fallbacks(case, stage, valid):
    fold = make_fold(3, seed=6, outlier_rate=0.0)
    z, conf, cfg = fold["points2d"].copy(), fold["confidence"].copy(), RefineConfig()
    if case == "unconfident":
        conf[:] = 0.1
    elif case == "tight_threshold":  # no 4-point set agrees to 1e-9 px with noisy points
        cfg = RefineConfig(ransac_reproj_px=1e-9, ransac_iterations=50)
    else:
        z[:, 3:] = np.nan
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, conf, cfg)
    assert (init.stage == stage).all()
    assert (init.valid == valid).all()
    assert np.all(np.isfinite(init.q)) and np.all(np.isfinite(init.t))
    if stage == EPNP:  # EPnP's least-squares pose is kept, but no point agrees to 1e-9 px
        rot, rel_t = _errors(init, fold)
        assert rot.max() < 2.0 and rel_t.max() < 0.1


# Two mixed-up landmark sets of a satellite 37-48 m away in the quick set's 480 x 300 image
# (landmarks permuted or duplicated, 0.3-2 px noise): OpenCV's RANSAC puts them > 30x too far.
MIXED_UP = [
    (
        [[273.999, 186.318], [271.13, 175.663], [276.122, 183.194], [276.359, 183.455], [276.052, 183.406],
         [274.257, 179.72], [277.178, 185.491], [280.774, 193.985], [274.661, 183.49], [267.348, 173.72],
         [275.897, 180.82]],
        [0.1833290433747764, 0.5646746456463658, -0.3181861197376594, -0.7391147405009135],
        [2.4305611505500226, 2.1972379913710745, 47.77961367608323],
    ),
    (
        [[209.973, 141.329], [218.667, 141.831], [214.807, 138.801], [203.232, 150.588], [216.791, 140.995],
         [221.185, 129.423], [218.054, 132.854], [219.546, 142.351], [214.866, 140.864], [208.329, 137.818],
         [215.681, 139.01]],
        [0.4215433756085429, 0.5970767103977938, -0.11261975580413858, -0.6731399371480794],
        [-1.1749232485910808, -0.4082434261800386, 37.216452902793],
    ),
]


@pytest.mark.parametrize("case", range(len(MIXED_UP)))
def test_mixed_up_landmarks_never_give_a_valid_far_pose(case):
    uv, q, t = (np.array(a) for a in MIXED_UP[case])
    K, cfg = QUICK.K, RefineConfig()
    cv2.setRNGSeed(0)
    _, _, tvec, _ = cv2.solvePnPRansac(
        TANGO_LANDMARKS, uv, K, None, iterationsCount=cfg.ransac_iterations,
        reprojectionError=cfg.ransac_reproj_px, confidence=cfg.ransac_confidence, flags=cv2.SOLVEPNP_AP3P,
    )
    assert np.linalg.norm(tvec) > 10 * np.linalg.norm(t)  # what the OpenCV path returned
    alone = ransac_pnp(uv[None], TANGO_LANDMARKS, K, config=cfg)
    assert np.linalg.norm(alone.t) < 10 * np.linalg.norm(t)  # the absolute range (0.5-500 m)
    box = _boxes(project_np(q, t, TANGO_LANDMARKS, K)[None], 0.1, (QUICK.width, QUICK.height))
    prior = box_depth_range(box, TANGO_LANDMARKS, K, 0.1, cfg.ransac_depth_slack, (QUICK.width, QUICK.height))
    init = ransac_pnp(uv[None], TANGO_LANDMARKS, K, config=cfg, depth_range=prior)
    ratio = np.linalg.norm(init.t[0]) / np.linalg.norm(t)
    assert prior[0, 0] <= t[2] <= prior[0, 1]
    assert 0.5 < ratio < 2 or not init.valid[0]
    assert prior[0, 0] <= init.t[0, 2] <= prior[0, 1]


def test_a_range_that_excludes_the_truth_rejects_every_hypothesis():
    fold = make_fold(4, seed=2, outlier_rate=0.0)
    tz = fold["t_gt"][:, 2]
    prior = np.stack([tz * 3, tz * 4], -1)
    prior[0] = np.nan  # no prior for image 0
    init = ransac_pnp(fold["points2d"], TANGO_LANDMARKS, SPEED_K, None, fold["confidence"], depth_range=prior)
    assert init.valid[0] and not init.valid[1:].any()
    assert np.all((init.t[1:, 2] >= prior[1:, 0]) & (init.t[1:, 2] <= prior[1:, 1]))
    absolute = RefineConfig(ransac_depth_range_m=(100.0, 200.0))
    assert not ransac_pnp(fold["points2d"], TANGO_LANDMARKS, SPEED_K, None, fold["confidence"], absolute).valid.any()


@pytest.mark.parametrize("swap", [(0, 1), (4, 7), (8, 9)])
def test_a_candidate_recovers_a_swapped_landmark(swap):
    fold = make_fold(2, seed=9, outlier_rate=0.0, noise_px=0.2)
    z = fold["points2d"]
    i, j = swap
    cand = np.full(z.shape[:2] + (2, 2), np.nan)
    cand[:, :, 0] = z
    cand[:, [i, j], 0] = z[:, [j, i]]  # the decoder's points are swapped...
    cand[:, [i, j], 1] = z[:, [i, j]]  # ...the true positions are the second peaks
    conf = np.ones(cand.shape[:3])
    init = ransac_pnp(cand, TANGO_LANDMARKS, SPEED_K, None, conf)
    assert init.valid.all()
    assert np.all(init.choice[:, [i, j]] == 1) and np.all(np.delete(init.choice, [i, j], 1) == 0)
    assert np.allclose(init.points2d, z) and init.inliers.all()
    rot, rel_t = _errors(init, fold)
    assert rot.max() < 0.5 and rel_t.max() < 0.01
    # One candidate per landmark: the same pose as given the right points.
    plain = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K)
    assert np.allclose(init.q, plain.q, atol=1e-9) and np.allclose(init.t, plain.t, atol=1e-9)


@pytest.mark.parametrize("C", [1, 3])
def test_rerun_and_reversed_batch_give_identical_poses(C):
    fold = make_fold(12, seed=4, outlier_rate=0.1)
    z = np.repeat(fold["points2d"][:, :, None], C, 2)
    z[:, :, 1:] += np.random.default_rng(0).normal(size=z[:, :, 1:].shape) * 30  # decoys
    conf = np.repeat(fold["confidence"][:, :, None], C, 2)
    cfg = RefineConfig(ransac_iterations=300)  # C = 3: 4455 sets, so sampled
    a = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, conf, cfg)
    b = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, conf, cfg)
    r = ransac_pnp(z[::-1], TANGO_LANDMARKS, SPEED_K, None, conf[::-1], cfg)
    for x, y, w in zip(a, b, r):
        assert np.array_equal(x, y, equal_nan=True) and np.array_equal(x, w[::-1], equal_nan=True)
    assert a.valid.mean() >= 0.9


def _degenerate(name, z):
    z = z.copy()
    if name == "one_pixel":
        z[:] = z[0]
    elif name == "collinear":
        s = np.linspace(0, 1, len(z))[:, None]
        z[:] = z[0] + s * (z[1] - z[0]) * 5
    elif name == "three_finite":
        z[3:] = np.nan
    elif name == "all_nan":
        z[:] = np.nan
    elif name == "huge":
        z *= 1e30
    return z


@pytest.mark.parametrize("name", ["one_pixel", "collinear", "three_finite", "all_nan", "huge"])
def test_degenerate_inputs_give_the_failure_pose_and_leave_the_rest_alone(name):
    fold = make_fold(5, seed=7, outlier_rate=0.0)
    z, conf = fold["points2d"].copy(), fold["confidence"]
    z[2] = _degenerate(name, z[2])
    cfg = RefineConfig()
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, conf, cfg)
    assert not init.valid[2] and init.stage[2] == FAILED and not init.inliers[2].any()
    assert np.array_equal(init.q[2], [1, 0, 0, 0])
    middle = np.sqrt(np.prod(cfg.ransac_depth_range_m))
    assert np.isclose(init.t[2, 2], middle)
    # On the ray through the median landmark, clipped to an image's width beyond the frame.
    finite = np.all(np.isfinite(z[2]), -1)
    centre = np.median(z[2][finite], axis=0) if finite.any() else SPEED_K[:2, 2]
    centre = np.clip(centre, -SPEED_K[:2, 2], 3 * SPEED_K[:2, 2])
    expected = np.linalg.solve(SPEED_K, [*centre, 1.0]) * middle
    np.testing.assert_allclose(init.t[2], expected, rtol=1e-12)
    assert np.linalg.norm(init.t[2]) < 2 * middle  # 1e30-px points give no far-off ray
    assert all(np.all(np.isfinite(a)) for a in (init.q, init.t))
    clean = np.delete(np.arange(5), 2)
    alone = ransac_pnp(z[clean], TANGO_LANDMARKS, SPEED_K, None, conf[clean], cfg)
    assert alone.valid.all()
    for x, y in zip(init, alone):
        assert np.array_equal(x[clean], y, equal_nan=True)


def test_failure_pose_sits_in_the_middle_of_the_prior():
    z = np.full((1, 11, 2), np.nan)
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, depth_range=np.array([[10.0, 40.0]]))
    assert np.allclose(init.t, [[0, 0, 20.0]]) and not init.valid[0]


@pytest.mark.parametrize(
    "K, match",
    [
        (np.diag([0.0, 3000.0, 1.0]), "K must be a finite 3 x 3 camera matrix with fx, fy > 0"),
        (np.full((3, 3), np.nan), "K must be"),
        (np.eye(2), "K must be"),
        (np.array([[3000.0, 0, 960], [0, 3000, 600], [0, 1, 1]]), "K must be upper triangular"),
    ],
)
def test_bad_camera_is_named(K, match):
    with pytest.raises(JaxposeInputError, match=match):
        ransac_pnp(np.zeros((1, 11, 2)), TANGO_LANDMARKS, K)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"points2d": np.zeros((2, 11, 3))}, "points2d"),
        ({"confidence": np.ones((2, 10))}, "confidence"),
        ({"depth_range": np.ones((3, 2))}, "depth_range"),
        ({"depth_range": np.array([[5.0, 1.0], [1.0, 5.0]])}, r"depth_range rows \[0\]"),
        ({"dist": np.array([np.nan, 0, 0, 0, 0])}, "dist"),
    ],
)
def test_bad_inputs_are_named(kwargs, match):
    args = {"points2d": np.zeros((2, 11, 2)), "points3d": TANGO_LANDMARKS, "K": SPEED_K, **kwargs}
    with pytest.raises(JaxposeInputError, match=match):
        ransac_pnp(**args)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("ransac_depth_range_m", (5.0, 1.0), "ransac_depth_range_m"),
        ("ransac_depth_slack", 0.9, "ransac_depth_slack"),
        ("ransac_confidence", 1.0, "ransac_confidence"),
    ],
)
def test_bad_ransac_settings_are_named(field, value, match):
    with pytest.raises(JaxposeInputError, match=match):
        RefineConfig(**{field: value})


def test_distortion_is_undone_before_the_pinhole_maths():
    fold = make_fold(6, seed=8, outlier_rate=0.0, noise_px=0.1)
    dist = np.array([-0.2, 0.1, 1e-3, -1e-3, 0.0])
    rvec = [cv2.Rodrigues(quat_to_rotmat_np(q))[0] for q in fold["q_gt"]]
    z = np.stack([cv2.projectPoints(TANGO_LANDMARKS, r, t, SPEED_K, dist)[0][:, 0] for r, t in zip(rvec, fold["t_gt"])])
    z += fold["points2d"] - fold["clean"]  # the same noise
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, dist, fold["confidence"])
    assert init.valid.all()
    rot, rel_t = _errors(init, fold)
    assert rot.max() < 0.5 and rel_t.max() < 0.01
    assert np.allclose(init.points2d, z)  # the chosen points are the caller's (distorted) pixels


# --- the distance prior --------------------------------------------------------------------


def test_model_extents_of_a_box():
    corners = np.array(list(itertools.product([-1.0, 1.0], [-2.0, 2.0], [0.0, 0.5])))
    d_min, d_max, r = model_extents(corners)
    assert np.isclose(d_min, 0.5) and np.isclose(d_max, np.sqrt(4 + 16 + 0.25)) and np.isclose(r, np.sqrt(1 + 4 + 0.25))


@pytest.mark.parametrize("camera, depth", [(Camera.speed(), (3.0, 50.0)), (QUICK, (3.0, 50.0))])
def test_box_prior_covers_the_true_depth(camera, depth):
    rng = np.random.default_rng(11)
    K, size = camera.K, (camera.width, camera.height)
    q, t = _random_poses(rng, 4000, depth, K, size)
    uv = project_np(q, t, TANGO_LANDMARKS, K)
    boxes = _boxes(uv, 0.1, size)
    exact = box_depth_range(boxes, TANGO_LANDMARKS, K, 0.1, 1.0, size)  # no slack: the bounds alone
    slack = box_depth_range(boxes, TANGO_LANDMARKS, K, 0.1, 1.5, size)
    assert np.all((exact[:, 0] <= t[:, 2]) & (t[:, 2] <= exact[:, 1]))
    # Not absurdly wide: without slack the upper bound is a median 1.9x and at most ~3.6x the
    # true depth (and the box must be 1.5x too large before slack 1.5 cuts the truth off).
    upper = exact[:, 1] / t[:, 2]
    assert np.median(upper) < 2.2 and upper.max() < 4.0
    assert np.allclose(slack, exact * [1 / 1.5, 1.5])
    # A box cut by the border bounds the depth from above only.
    cut = (boxes[:, 0] <= -0.5) | (boxes[:, 2] >= size[0] - 0.5) | (boxes[:, 1] <= -0.5) | (boxes[:, 3] >= size[1] - 0.5)
    assert cut.any() and np.all(exact[cut, 0] <= t[cut, 2])


def test_box_prior_of_a_bad_box_is_no_prior():
    boxes = np.array([[10.0, 10.0, 10.0, 50.0], [np.nan, 0, 1, 1], [0.0, 0.0, 40.0, 40.0]])
    r = box_depth_range(boxes, TANGO_LANDMARKS, SPEED_K)
    assert np.array_equal(r[:2], [[0.0, np.inf], [0.0, np.inf]]) and np.all(np.isfinite(r[2]))
    with pytest.raises(JaxposeInputError, match="boxes"):
        box_depth_range(np.zeros((2, 3)), TANGO_LANDMARKS, SPEED_K)


@pytest.mark.parametrize("text, value", [("[1, 50]", (1.0, 50.0)), ("null", None)])
def test_depth_range_setting_loads_from_the_command_line(text, value):
    from jaxpose.config import load_config

    assert load_config(overrides=[f"pose.ransac_depth_range_m={text}"]).pose.ransac_depth_range_m == value


@pytest.mark.parametrize("from_inliers", [False, True])
def test_refinement_points_are_the_consensus_set_of_valid_poses(from_inliers):
    fold = make_fold(4, seed=8, outlier_rate=0.2)
    z = fold["points2d"].copy()
    z[3, 3:] = np.nan  # no valid pose: its points stay as they are
    init = ransac_pnp(z, TANGO_LANDMARKS, SPEED_K, None, fold["confidence"], RefineConfig())
    assert init.valid[:3].all() and not init.valid[3] and not init.inliers[:3].all()
    points = init.refinement_points(RefineConfig(refine_from_inliers=from_inliers))
    if not from_inliers:
        assert points is init.points2d
        return
    excluded = np.isnan(points).all(-1)
    np.testing.assert_array_equal(excluded[:3], ~init.inliers[:3])
    np.testing.assert_array_equal(points[:3][init.inliers[:3]], init.points2d[:3][init.inliers[:3]])
    np.testing.assert_array_equal(points[3], init.points2d[3])
