"""Geometry against an independent NumPy formula of conventions.md."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.geometry import (
    Camera,
    project,
    quat_normalize,
    quat_to_rotmat,
    quat_to_rotvec,
    rotmat_to_quat,
    rotmat_to_rotvec,
    rotvec_to_quat,
    rotvec_to_rotmat,
)

TANGO = np.array(
    [
        [0.369404, -0.384573, 0.321748], [0.367863, 0.383614, 0.322202],
        [-0.368812, 0.382770, 0.322155], [-0.368010, -0.383196, 0.322258],
        [0.368158, -0.262376, 0.000147], [0.368594, 0.302547, 0.001741],
        [-0.367175, 0.303800, 0.001749], [-0.366391, -0.258689, 0.003033],
        [0.305652, -0.580066, 0.251370], [0.542594, 0.488809, 0.254122],
        [-0.544964, 0.487409, 0.253876],
    ]
)


def numpy_quat2rotm(q):
    """MATLAB quat2rotm, written independently from the library's formula."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def numpy_project(q, r, X):
    K = np.array([[0.0176 / 5.86e-6, 0, 960], [0, 0.0176 / 5.86e-6, 600], [0, 0, 1]])
    p = X @ numpy_quat2rotm(q).T + r
    uvw = p @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def random_quats(n, seed=0):
    return np.asarray(quat_normalize(jnp.asarray(np.random.default_rng(seed).normal(size=(n, 4)))))


def test_speed_camera_matches_conventions():
    cam = Camera.speed()
    np.testing.assert_allclose(cam.K, [[3003.41296928, 0, 960], [0, 3003.41296928, 600], [0, 0, 1]], rtol=1e-11)
    assert (cam.width, cam.height) == (1920, 1200)


@pytest.mark.parametrize("seed", range(4))
def test_projection_matches_numpy_formula(seed):
    rng = np.random.default_rng(seed)
    q = random_quats(1, seed)[0]
    r = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(4, 40)])
    uv = np.asarray(project(jnp.asarray(q), jnp.asarray(r), jnp.asarray(TANGO), Camera.speed()))
    np.testing.assert_allclose(uv, numpy_project(q, r, TANGO), atol=1e-9, rtol=0)


def test_projection_of_body_origin_is_principal_point_on_axis():
    uv = project(jnp.array([1.0, 0, 0, 0]), jnp.array([0.0, 0, 10]), jnp.zeros((1, 3)), Camera.speed())
    np.testing.assert_allclose(uv, [[960.0, 600.0]], atol=1e-12)


def test_rotation_matrix_is_hamilton_quat2rotm():
    q = random_quats(20)
    R = np.asarray(quat_to_rotmat(jnp.asarray(q)))
    for qi, Ri in zip(q, R):
        np.testing.assert_allclose(Ri, numpy_quat2rotm(qi), atol=1e-14)
    # 90 deg about z maps x to y.
    q90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(jnp.asarray(q90))) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_q_and_minus_q_same_rotation():
    q = jnp.asarray(random_quats(10))
    np.testing.assert_allclose(quat_to_rotmat(q), quat_to_rotmat(-q), atol=1e-15)
    np.testing.assert_allclose(quat_to_rotvec(q), quat_to_rotvec(-q), atol=1e-14)


@pytest.mark.parametrize(
    "special",
    [
        np.array([1.0, 0, 0, 0]),  # identity
        np.array([0.0, 1, 0, 0]),  # 180 deg about x
        np.array([0.0, 0, 0, 1]),  # 180 deg about z
        np.array([0.0, 1, 1, 0]) / np.sqrt(2),  # 180 deg, oblique axis
        np.array([1.0, 1e-5, -2e-5, 0]),  # tiny rotation
        None,
    ],
)
def test_round_trips(special):
    q = jnp.asarray(random_quats(50) if special is None else quat_normalize(jnp.asarray(special))[None])
    R = quat_to_rotmat(q)
    q_back = rotmat_to_quat(R)
    # Equal up to sign (both q and -q are valid at w = 0).
    err = jnp.minimum(jnp.abs(q_back - q).max(-1), jnp.abs(q_back + q).max(-1))
    assert float(err.max()) < 1e-12
    w = quat_to_rotvec(q)
    np.testing.assert_allclose(rotvec_to_rotmat(w), R, atol=1e-12)
    np.testing.assert_allclose(rotmat_to_rotvec(rotvec_to_rotmat(w)), w, atol=1e-9)
    np.testing.assert_allclose(quat_to_rotmat(rotvec_to_quat(w)), R, atol=1e-12)


def test_rotvec_against_scipy():
    from scipy.spatial.transform import Rotation

    w = np.random.default_rng(3).normal(size=(30, 3))
    np.testing.assert_allclose(rotvec_to_rotmat(jnp.asarray(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)


@pytest.mark.parametrize(
    "fn, x0",
    [
        (lambda w: rotvec_to_rotmat(w), jnp.zeros(3)),
        (lambda w: rotvec_to_quat(w), jnp.zeros(3)),
        (lambda q: quat_to_rotvec(q), jnp.array([1.0, 0, 0, 0])),
        (lambda q: quat_to_rotvec(q), jnp.array([0.0, 1, 0, 0])),
        (lambda q: quat_to_rotmat(q), jnp.array([1.0, 0, 0, 0])),
        (lambda R: rotmat_to_quat(R), jnp.eye(3)),
        (lambda R: rotmat_to_quat(R), jnp.diag(jnp.array([1.0, -1, -1]))),
    ],
)
def test_gradients_finite_at_special_points(fn, x0):
    jac = jax.jit(jax.jacfwd(fn))(x0)
    jac_r = jax.jit(jax.jacrev(fn))(x0)
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(jac_r))


def test_rotvec_jacobian_at_zero_is_skew_generator():
    # d(R v)/dw at w = 0 is -[v]x: checks the small-angle branch, not just finiteness.
    v = jnp.array([0.3, -0.2, 0.5])
    J = jax.jacfwd(lambda w: rotvec_to_rotmat(w) @ v)(jnp.zeros(3))
    expected = -np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    np.testing.assert_allclose(J, expected, atol=1e-14)


def test_rotvec_gradient_continuous_across_small_angle_switch():
    v = jnp.array([0.3, -0.2, 0.5])
    f = lambda w: jnp.sum(rotvec_to_rotmat(w) @ v)
    d = jnp.array([1.0, 2.0, -0.5]) / np.sqrt(5.25)
    g_in = jax.grad(f)(d * 0.999e-3)
    g_out = jax.grad(f)(d * 1.001e-3)
    np.testing.assert_allclose(g_in, g_out, atol=1e-5)


def test_scaled_camera_maps_pixel_centres_like_cv2_resize():
    cam = Camera.speed().scaled(0.25)
    assert (cam.width, cam.height) == (480, 300)
    # Pixel centre u in the full image lands at 0.25 (u + 0.5) - 0.5 in the resized one.
    X = jnp.asarray(TANGO)
    q, t = jnp.asarray(random_quats(1)[0]), jnp.array([0.1, -0.2, 8.0])
    full = project(q, t, X, Camera.speed())
    np.testing.assert_allclose(project(q, t, X, cam), 0.25 * (full + 0.5) - 0.5, atol=1e-9)


def test_distortion_matches_opencv(tmp_path):
    import cv2

    cam = Camera(
        K=np.array([[2988.6, 0, 960.2], [0, 2988.3, 600.5], [0, 0, 1]]),
        dist=np.array([-0.223, 0.51, -0.00066, -0.00021, -0.98]),
        width=1920,
        height=1200,
    )
    q, t = random_quats(1, 5)[0], np.array([0.2, 0.1, 6.0])
    uv = np.asarray(project(jnp.asarray(q), jnp.asarray(t), jnp.asarray(TANGO), cam))
    rvec = cv2.Rodrigues(numpy_quat2rotm(q))[0]
    ref = cv2.projectPoints(TANGO, rvec, t, cam.K, cam.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(uv, ref, atol=1e-6)
    # And a SPEED+ camera.json round trip.
    import json

    (tmp_path / "camera.json").write_text(json.dumps(cam.to_json()))
    back = Camera.from_json(tmp_path / "camera.json")
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)
    assert (back.width, back.height) == (1920, 1200)


def test_jit_vmap_projection():
    q = jnp.asarray(random_quats(8))
    t = jnp.tile(jnp.array([0.0, 0.0, 10.0]), (8, 1))
    cam = Camera.speed()
    batched = jax.jit(lambda q, t: project(q, t, jnp.broadcast_to(jnp.asarray(TANGO), (8, 11, 3)), cam))(q, t)
    single = jax.vmap(lambda qi, ti: project(qi, ti, jnp.asarray(TANGO), cam))(q, t)
    np.testing.assert_allclose(batched, single, atol=1e-10)


def test_library_tango_landmarks_are_the_conventions_table():
    from jaxpose.data.tango import TANGO_LANDMARKS

    np.testing.assert_array_equal(TANGO_LANDMARKS, TANGO)
