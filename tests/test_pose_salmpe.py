"""SA-LMPE: exactness, noise and outliers against a float64 reference, batching, degenerate
images, gradients in both adjoint modes, pose uncertainty.

Every batched call uses B = 8 images and one config, so that jit compiles once."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from experiments.bench_refine import SPEED_K, make_fold
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry.host import project_np
from jaxpose.geometry import Camera
from jaxpose.metrics import rotation_error_rad
from jaxpose.pose import Correspondences, RefineConfig, Schedule, ransac_pnp, salmpe, salmpe_jit

B = 8
CFG = RefineConfig()  # the defaults: the final round is polished to LM's tolerance
CAMERA = Camera.speed()


def perturbed_init(fold, seed=0, angle_deg=2.0):
    rng = np.random.default_rng(seed)
    n = len(fold["q_gt"])
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    d = Rotation.from_rotvec(np.radians(angle_deg) * axis)
    q = (d * Rotation.from_quat(fold["q_gt"], scalar_first=True)).as_quat(scalar_first=True)
    return q, fold["t_gt"] * (1 + 0.02 * rng.normal(size=(n, 1)))


def run(points2d, q0, t0, confidence=None, config=CFG, depth_range=None):
    res = salmpe(Correspondences.create(points2d, TANGO_LANDMARKS, CAMERA, q0, t0, confidence, depth_range), config=config)
    return jax.tree.map(np.asarray, res)


def pose_errors(res, fold):
    """Rotation error (rad, accurate near 0) and relative translation error per image."""
    rot = np.asarray(rotation_error_rad(jnp.asarray(fold["q_gt"]), jnp.asarray(res.q)))
    return rot, np.linalg.norm(res.t - fold["t_gt"], axis=1) / np.linalg.norm(fold["t_gt"], axis=1)


@pytest.fixture(scope="module")
def noisy():
    """Gaussian noise only, small enough that no point exceeds eps_min = 4 px."""
    fold = make_fold(B, seed=10, outlier_rate=0.0, noise_px=0.3)
    q0, t0 = perturbed_init(fold)
    return fold, q0, t0, run(fold["points2d"], q0, t0, fold["confidence"])


def test_noiseless_gives_exact_pose(noisy):
    fold, q0, t0, _ = noisy
    res = run(fold["clean"], q0, t0, fold["confidence"])
    rot, rel_t = pose_errors(res, fold)
    assert rot.max() < 1e-8 and rel_t.max() < 1e-8
    assert res.lm_converged.all() and res.inliers.all()


def test_float32_landmarks_reuse_the_float64_compilation(noisy):
    """`salmpe` casts its input to pose.dtype before its jit: a net's float32 landmarks do not
    compile SA-LMPE again (each compilation of it is seconds)."""
    fold, q0, t0, res64 = noisy
    before = salmpe_jit._cache_size()  # the jit's traced signatures (the fixture's made one)
    assert before > 0
    f32 = lambda a: np.asarray(a, np.float32)
    res32 = run(f32(fold["points2d"]), f32(q0), f32(t0), f32(fold["confidence"]))
    assert salmpe_jit._cache_size() == before
    assert res32.q.dtype == np.float64
    # The same refinement of inputs rounded to float32 (~1e-4 px at these coordinates).
    np.testing.assert_allclose(res32.q, res64.q, atol=1e-5)
    np.testing.assert_allclose(res32.t, res64.t, rtol=1e-5)


def _reference_pose(z, kept, q_start, t_start, a):
    """float64 scipy solve of the same objective sum L_a(||r_i||), written in NumPy."""

    def residuals(x):
        q = Rotation.from_rotvec(x[:3]).as_quat(scalar_first=True)
        r = z[kept] - project_np(q, x[3:], TANGO_LANDMARKS[kept], SPEED_K)
        s = np.sum(r * r, 1, keepdims=True)
        rho = np.where(s <= a * a, s, 2 * a * np.sqrt(s) - a * a)
        return (np.sqrt(rho / np.maximum(s, 1e-300)) * r).ravel()

    x0 = np.r_[Rotation.from_quat(q_start, scalar_first=True).as_rotvec(), t_start]
    x = least_squares(residuals, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm").x
    q = Rotation.from_rotvec(x[:3]).as_quat(scalar_first=True)
    return q * np.sign(q[0]), x[3:]


def test_noise_on_par_with_float64_reference(noisy):
    fold, _, _, res = noisy
    assert res.lm_converged.all() and res.inliers.all()
    for b in range(B):  # the last round fits all points with delta = delta_min
        q_ref, t_ref = _reference_pose(fold["points2d"][b], res.round_inliers[b, -2], fold["q_gt"][b],
                                       fold["t_gt"][b], CFG.delta_min)
        assert float(rotation_error_rad(jnp.asarray(q_ref), jnp.asarray(res.q[b]))) < 1e-6
        np.testing.assert_allclose(res.t[b], t_ref, rtol=1e-6)
    rot, rel_t = pose_errors(res, fold)
    assert np.degrees(rot).max() < 0.5 and rel_t.max() < 0.02  # noise-limited, not failed


@pytest.mark.parametrize("offset_px", [40.0, 300.0])
def test_gross_outliers_are_masked_and_pose_recovers(noisy, offset_px):
    fold, q0, t0, _ = noisy
    z = fold["points2d"].copy()
    bad = np.zeros((B, 11), bool)
    bad[:, [1, 8]] = True  # a panel corner and an antenna tip
    z[bad] += offset_px * np.array([0.6, -0.8])
    res = run(z, q0, t0, fold["confidence"])
    np.testing.assert_array_equal(res.inliers, ~bad)
    for b in range(B):  # the pose is the one fitted to the true inliers alone
        q_ref, t_ref = _reference_pose(z[b], ~bad[b], fold["q_gt"][b], fold["t_gt"][b], CFG.delta_min)
        assert float(rotation_error_rad(jnp.asarray(q_ref), jnp.asarray(res.q[b]))) < 1e-6
        np.testing.assert_allclose(res.t[b], t_ref, rtol=1e-6)


def test_an_image_is_refined_as_if_alone_in_its_batch(noisy):
    """No image's result depends on the others of its batch: a batch of copies of one image
    (the same shapes, so the same compiled program) gives that image's result bit for bit."""
    fold, q0, t0, res = noisy
    for b in (2, 5):
        copies = lambda a: np.repeat(a[b : b + 1], B, axis=0)
        alone = run(copies(fold["points2d"]), copies(q0), copies(t0), copies(fold["confidence"]))
        for name, value in alone._asdict().items():
            for row in (0, B - 1):
                np.testing.assert_array_equal(value[row], getattr(res, name)[b], err_msg=name)


def test_the_one_scan_path_refines_as_the_split_one(noisy):
    """The unrolled adjoint's forward pass (every round in one scan, the last polished under a
    cond on the round index: the schedule tuning's path) gives the implicit path's poses and
    masks at the defaults. Its derivative is checked with pytest -m slow
    (test_smooth_mask_under_the_implicit_adjoint)."""
    fold, q0, t0, res = noisy
    one_scan = run(fold["points2d"], q0, t0, fold["confidence"], config=dataclasses.replace(CFG, adjoint="unrolled"))
    np.testing.assert_array_equal(one_scan.inliers, res.inliers)
    np.testing.assert_array_equal(one_scan.round_inliers, res.round_inliers)
    assert one_scan.lm_converged.all() and res.lm_converged.all()
    np.testing.assert_allclose(one_scan.q, res.q, atol=1e-9)
    np.testing.assert_allclose(one_scan.t, res.t, rtol=1e-9)
    assert not np.allclose(one_scan.q, q0, atol=1e-6)  # the refinement moved the poses


def test_degenerate_images_are_flagged_and_do_not_affect_the_batch(noisy):
    fold, q0, t0, res = noisy
    z, q_init, t_init = fold["points2d"].copy(), q0.copy(), t0.copy()
    z[0] = np.nan  # no usable point
    z[1, 3:] = np.nan  # 3 usable points
    t_init[2] = -t_init[2]  # every landmark behind the camera
    q_init[3] = np.nan  # NaN initial pose
    z[4, [0, 5]] = np.nan  # two missing landmarks: still fine
    out = run(z, q_init, t_init, fold["confidence"])
    for name, value in out._asdict().items():
        assert not np.any(np.isnan(value)), name
    assert not out.lm_converged[:4].any() and out.lm_converged[4:].all()
    assert not out.valid[:4].any() and out.valid[4:].all()
    np.testing.assert_allclose(out.q[:3], q_init[:3] * np.sign(q_init[:3, :1]), atol=1e-12)
    np.testing.assert_allclose(out.t[:3], t_init[:3])
    np.testing.assert_array_equal(out.q[3], [1.0, 0.0, 0.0, 0.0])
    assert not out.inliers[:4].any() and np.isinf(out.pose_std[:4]).all()
    assert not out.inliers[4, [0, 5]].any()
    for name in ("q", "t", "pose_std", "inliers", "valid", "lm_converged", "num_steps"):
        np.testing.assert_array_equal(getattr(out, name)[5:], getattr(res, name)[5:])


# --- bad input (issue 14): each case in image 0 of a batch whose other 7 are clean ------------

BAD_INPUTS = ("one_pixel", "collinear", "three_finite", "all_nan", "times_1e30", "permuted", "one_1000px_off",
              "init_behind", "init_1000x_far")


def _bad_image(case, fold, q0, t0):
    """Image 0's landmarks and initial pose for ``case``: RANSAC's (as the refine CLI runs it)
    unless the case is about the initial pose."""
    z = fold["points2d"][0].copy()
    if case == "one_pixel":
        z[:] = z[0]
    elif case == "collinear":
        z = z[0] + np.linspace(0, 1, 11)[:, None] * (z[1] - z[0])
    elif case == "three_finite":
        z[3:] = np.nan
    elif case == "all_nan":
        z[:] = np.nan
    elif case == "times_1e30":
        z *= 1e30
    elif case == "permuted":
        z = z[np.random.default_rng(0).permutation(11)]
    elif case == "one_1000px_off":
        z[2] += 1000.0 * np.array([0.6, 0.8])
    if case == "init_behind":
        return z, q0[0], -t0[0]
    if case == "init_1000x_far":
        return z, q0[0], 1000 * t0[0]
    init = ransac_pnp(z[None], TANGO_LANDMARKS, SPEED_K, None, fold["confidence"][:1], CFG)
    return z, init.q[0], init.t[0]


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_is_flagged_and_leaves_the_batch_alone(noisy, case):
    fold, q0, t0, res = noisy
    z, q_init, t_init = fold["points2d"].copy(), q0.copy(), t0.copy()
    z[0], q_init[0], t_init[0] = _bad_image(case, fold, q0, t0)
    out = run(z, q_init, t_init, fold["confidence"])
    for name, value in out._asdict().items():
        assert not np.any(np.isnan(value)), name
    # The clean images come back valid with the poses they get without the bad one.
    assert out.valid[1:].all() and res.valid[1:].all()
    for name in ("q", "t", "inliers", "valid", "lm_converged", "pose_std"):
        np.testing.assert_array_equal(getattr(out, name)[1:], getattr(res, name)[1:], err_msg=name)
    rot, rel_t = pose_errors(jax.tree.map(lambda a: a[:1], out), jax.tree.map(lambda a: a[:1], fold))
    if case == "one_1000px_off":  # the landmark is dropped, the pose is as good as the others'
        assert out.valid[0] and not out.inliers[0, 2] and out.inliers[0].sum() == 10
        assert np.degrees(rot[0]) < 0.5 and rel_t[0] < 0.02
    elif case == "init_1000x_far":  # far outside the depth range, and LM does not come back:
        # a solve that ends beyond valid_max_depth_m returns its initial pose
        assert not out.valid[0] and not out.lm_converged[0] and not out.inliers[0].any()
        np.testing.assert_allclose(out.t[0], t_init[0])
    else:
        assert not out.valid[0]
    if case in ("one_pixel", "collinear", "three_finite", "all_nan", "init_behind"):
        # Not solved: the initial pose comes back, no inliers, no uncertainty.
        np.testing.assert_allclose(out.t[0], t_init[0])
        assert not out.lm_converged[0] and not out.inliers[0].any() and np.isinf(out.pose_std[0]).all()


def test_a_pose_beyond_the_depth_range_is_moved_onto_its_nearer_bound(noisy):
    """A solve outside corr.depth_range (what the image's box allows) keeps its rotation and
    the ray of its body origin, at the nearer bound's depth, flagged invalid; a range that
    holds the solve changes nothing."""
    fold, q0, t0, free = noisy
    z = free.t[:, 2]
    lo, hi = 0.5 * z, 2.0 * z
    hi[4:6] = 0.8 * z[4:6]  # the solve lies beyond the range
    lo[6:] = 1.5 * z[6:]  # ... or before it
    res = run(fold["points2d"], q0, t0, fold["confidence"], depth_range=np.stack([lo, hi], -1))
    np.testing.assert_array_equal(res.q, free.q)
    np.testing.assert_array_equal(res.t[:4], free.t[:4])
    np.testing.assert_array_equal(res.valid[:4], free.valid[:4])
    np.testing.assert_allclose(res.t[4:, 2], np.concatenate([hi[4:6], lo[6:]]), rtol=1e-12)
    np.testing.assert_allclose(res.t[4:] / res.t[4:, 2:], free.t[4:] / free.t[4:, 2:], rtol=1e-12)
    assert free.valid.all() and not res.valid[4:].any()
    np.testing.assert_array_equal(res.pose_std[:4], free.pose_std[:4])
    assert np.isinf(res.pose_std[4:]).all()  # not an LM solution: no uncertainty from it


@pytest.mark.parametrize("row", [[1.0, 0.5], [-1.0, 2.0], [np.nan, 2.0]])
def test_bad_depth_range_is_an_error_naming_it(row):
    fold = make_fold(2, seed=1)
    with pytest.raises(JaxposeInputError, match=r"depth_range rows \[1\]"):
        Correspondences.create(fold["points2d"], TANGO_LANDMARKS, CAMERA, fold["q_gt"], fold["t_gt"],
                               depth_range=np.array([[0.0, np.inf], row]))


def test_close_range_keeps_landmarks_in_front():
    fold = make_fold(B, seed=11, outlier_rate=0.1, range_m=(1.0, 1.3))
    q0, t0 = perturbed_init(fold, angle_deg=5.0)
    res = run(fold["points2d"], q0, t0, fold["confidence"])
    R = Rotation.from_quat(res.q, scalar_first=True).as_matrix()
    depth = np.einsum("bij,nj->bni", R, TANGO_LANDMARKS)[..., 2] + res.t[:, None, 2]
    assert np.all(depth[res.inliers] > 0) and res.lm_converged.mean() >= 0.5


def test_pose_std_grows_with_noise(noisy):
    fold, q0, t0, res = noisy
    z4 = fold["clean"] + 4 * (fold["points2d"] - fold["clean"])
    res4 = run(z4, q0, t0, fold["confidence"])
    assert np.all(np.isfinite(res.pose_std)) and np.all(res.pose_std > 0)
    ratio = np.median(res4.pose_std / res.pose_std, axis=0)
    assert np.all((ratio > 2.5) & (ratio < 6))
    # the rotation std (deg) is of the order of the actual rotation error
    rot, _ = pose_errors(res, fold)
    assert 0.1 < np.degrees(rot).mean() / np.linalg.norm(res.pose_std[:, :3], axis=1).mean() < 10


# --- gradients ------------------------------------------------------------------------

# At the default settings: two images without gross outliers, one with two, and one without
# usable landmarks (it must not disturb the others' gradients with respect to the shared
# landmarks and K).
GRAD_B = 4
GRAD_CFG = RefineConfig()


@pytest.fixture(scope="module")
def grad_problem():
    # Most residuals beyond delta_min = 1 px (the linear zone), none near eps_min = 4 px.
    fold = make_fold(GRAD_B, seed=12, outlier_rate=0.0, noise_px=0.6, range_m=(4.0, 8.0))
    q0, t0 = perturbed_init(fold)
    z = fold["points2d"].copy()
    z[2, [1, 8]] += 40.0 * np.array([0.6, -0.8])
    z[3] = np.nan
    rng = np.random.default_rng(3)
    weights = (jnp.asarray(rng.normal(size=(GRAD_B, 4))), jnp.asarray(rng.normal(size=(GRAD_B, 3))))
    # Image 1's box allows no more than 0.8 of its depth: its pose is moved onto that bound,
    # so the derivatives of the move are checked too.
    depth_range = np.tile([0.0, np.inf], (GRAD_B, 1))
    depth_range[1, 1] = 0.8 * fold["t_gt"][1, 2]
    theta = {
        "corr": Correspondences.create(z, TANGO_LANDMARKS, CAMERA, q0, t0, depth_range=depth_range),
        "delta_min": jnp.asarray(GRAD_CFG.delta_min),  # the final round's Huber scale
    }
    return weights, theta


def field(theta, name):
    """``name`` of theta: delta_min, or a field of its Correspondences."""
    return theta[name] if name in theta else getattr(theta["corr"], name)


def with_field(theta, name, value):
    if name in theta:
        return {**theta, name: value}
    return {**theta, "corr": dataclasses.replace(theta["corr"], **{name: value})}


_VALUE_AND_GRAD = {}


def value_and_grad(mode, grad_problem):
    """jit(value_and_grad) of <w, (q, t)> of the batch, with the masks as auxiliary output."""
    if mode not in _VALUE_AND_GRAD:
        (wq, wt), _ = grad_problem
        cfg = dataclasses.replace(GRAD_CFG, adjoint=mode)
        schedule = Schedule.from_config(cfg)

        def loss(theta):
            # The gradient is taken with respect to the Correspondences itself (a pytree);
            # the initial poses and confidences are held fixed.
            corr = theta["corr"]
            fixed = {k: jax.lax.stop_gradient(getattr(corr, k)) for k in ("q0", "t0", "confidence")}
            corr = dataclasses.replace(corr, **fixed)
            res = salmpe_jit(corr, schedule._replace(delta_min=theta["delta_min"]), config=cfg)
            return jnp.sum(wq * res.q) + jnp.sum(wt * res.t), (res.round_inliers, res.lm_converged, res.valid)

        _VALUE_AND_GRAD[mode] = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return _VALUE_AND_GRAD[mode]


# The unrolled mode's check takes ~40 s alone here (most of it compiling): it and
# test_pose_lmpe's unrolled LMPE gradient check (~25 s) are marked slow (pytest -m slow);
# the tuned-schedule gradient (test_ablate_pose) goes through the unrolled adjoint by default
# (without polish), test_the_one_scan_path_refines_as_the_split_one through its forward pass.
# points2d covers the implicit adjoint at the defaults in the default run; the shared inputs
# (each a separate compilation of the whole derivative) run with pytest -m slow.
SLOW = pytest.mark.slow


@pytest.mark.parametrize("name", ["points2d", pytest.param("points3d", marks=SLOW),
                                  pytest.param("K", marks=SLOW), pytest.param("delta_min", marks=SLOW)])
@pytest.mark.parametrize("mode", ["implicit", pytest.param("unrolled", marks=pytest.mark.slow)])
def test_gradients_match_finite_differences_at_the_defaults(grad_problem, mode, name):
    """Issue 15: the final round is polished to its optimum, so the implicit adjoint's
    gradients agree with central differences of the same function to 1e-4 relative."""
    theta = grad_problem[-1]
    f = value_and_grad(mode, grad_problem)
    (_, (masks, lm_converged, valid)), grads = f(theta)
    valid = np.asarray(valid)
    assert np.asarray(lm_converged[:3]).all() and valid[[0, 2]].all() and not valid[1] and not valid[3]
    assert not np.asarray(masks[2, -1, [1, 8]]).any()  # the outliers are out
    assert isinstance(grads["corr"], Correspondences)
    for key, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.isfinite(np.asarray(g))), key
    rng = np.random.default_rng(4)
    # The solves are exact to ~1e-9 in the pose, so the steps are as large as keeps that noise
    # small and every mask unchanged, about 1e-2 px at the image (2e-5 m of a landmark 6 m
    # away). Central differences at h and h/2 are extrapolated (Richardson) to cancel their
    # h^2 error, which dominates for the landmarks: points3d's was 9e-3 relative at 1e-4 m,
    # 4e-4 at 2e-5 m, and the extrapolation's 5e-6. delta_min's gradient is small (3e-3) and
    # its error is the solves' noise, which the extrapolation amplifies (3e-4 relative, both
    # adjoints alike): a plain central difference. (Measured on this problem.)
    h, extrapolate = {"points2d": (1e-2, True), "points3d": (2e-5, True), "K": (1e-1, True),
                      "delta_min": (1e-2, False)}[name]
    for _ in range(2):
        x = field(theta, name)
        v = rng.normal(size=np.shape(x))
        if name == "K":  # fx, fy, cx, cy only
            v = v * np.array([[1, 0, 1], [0, 1, 1], [0, 0, 0]])
        v = jnp.asarray(np.nan_to_num(v * np.isfinite(np.asarray(x))))

        def central(step):
            (plus, (m_plus, _, _)), _ = f(with_field(theta, name, x + step * v))
            (minus, (m_minus, _, _)), _ = f(with_field(theta, name, x - step * v))
            # No point changed its inlier status in any round.
            np.testing.assert_array_equal(m_plus, masks, err_msg=name)
            np.testing.assert_array_equal(m_minus, masks, err_msg=name)
            return float((plus - minus) / (2 * step))

        fd = (4 * central(h / 2) - central(h)) / 3 if extrapolate else central(h)
        analytic = float(jnp.sum(jnp.where(jnp.isfinite(x), field(grads, name), 0.0) * v))
        assert abs(fd) > 1e-6, name  # the direction matters
        np.testing.assert_allclose(analytic, fd, rtol=1e-4, err_msg=name)


@pytest.mark.slow  # the one-scan-with-a-cond path's forward pass runs by default (test_the_one_scan_path_...)
def test_smooth_mask_under_the_implicit_adjoint(grad_problem):
    """With the smooth mask every round carries a derivative (one scan, the last round
    polished under a cond): the implicit adjoint's gradient with respect to the landmarks is
    finite and agrees with central differences. The earlier rounds are not at their optimum,
    so the adjoint is only close there: 1e-3 relative (measured: 6.2e-4)."""
    _, theta = grad_problem
    corr = theta["corr"]
    cfg = dataclasses.replace(GRAD_CFG, mask_softness_px=2.0)
    w = np.random.default_rng(5).normal(size=7)

    def loss(z):
        res = salmpe_jit(dataclasses.replace(corr, points2d=z), Schedule.from_config(cfg), config=cfg)
        return jnp.sum(res.q * w[:4]) + jnp.sum(res.t * w[4:])

    z = jnp.where(jnp.isfinite(corr.points2d), corr.points2d, 0.0)
    ok = np.isfinite(np.asarray(corr.points2d))
    value_and_grad = jax.jit(jax.value_and_grad(lambda z: loss(jnp.where(ok, z, np.nan))))
    _, g = value_and_grad(z)
    assert np.all(np.isfinite(np.asarray(g)))
    v = jnp.asarray(np.random.default_rng(6).normal(size=z.shape) * ok)
    h = 1e-3
    fd = (value_and_grad(z + h * v)[0] - value_and_grad(z - h * v)[0]) / (2 * h)
    assert abs(float(fd)) > 1e-6
    np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-3)
