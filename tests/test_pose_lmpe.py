"""LMPE pieces: the Huber rescaling is Ceres' HuberLoss, cheirality and masks in the residual,
the closed-form Jacobian is autodiff's, the own LM is optimistix's step for step, and one
LMPE solve recovers an exact pose."""

import jax
import jax.numpy as jnp
import optimistix as optx
import numpy as np
import pytest

from experiments.bench_refine import SPEED_K, make_fold
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.geometry import quat_to_rotmat, rotvec_to_rotmat
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.lmpe import (
    PENALTY_PX,
    Problem,
    _LevenbergMarquardt,
    _unrolled_lm,
    huber_rescale,
    lmpe,
    reprojection,
    robust_residuals,
)


def ceres_huber_rho(s, a):
    """Ceres HuberLoss(a): rho(s) = s for s <= a^2, else 2 a sqrt(s) - a^2."""
    return np.where(s <= a * a, s, 2 * a * np.sqrt(s) - a * a)


@pytest.mark.parametrize("a", [1.0, 5.0, 25.0])
def test_huber_rescale_is_ceres_huber_loss(a):
    r = np.random.default_rng(0).normal(size=(200, 2)) * 3 * a
    eu, ev = huber_rescale(jnp.asarray(r[:, 0]), jnp.asarray(r[:, 1]), jnp.asarray(a))
    np.testing.assert_allclose(np.asarray(eu**2 + ev**2), ceres_huber_rho((r**2).sum(1), a), rtol=1e-12)
    # e is parallel to r
    np.testing.assert_allclose(np.asarray(eu * r[:, 1] - ev * r[:, 0]), 0, atol=1e-9)


@pytest.mark.parametrize("a", [1.0, 5.0])
def test_huber_rescale_gradient_is_exact(a):
    """Autodiff of 0.5 ||e||^2 is the gradient of 0.5 rho (what LM and the adjoints use)."""

    def loss(r, a):
        eu, ev = huber_rescale(r[:, 0], r[:, 1], a)
        return 0.5 * jnp.sum(eu**2 + ev**2)

    r = jnp.asarray(np.random.default_rng(1).normal(size=(50, 2)) * 3 * a)
    g_r, g_a = jax.jit(jax.grad(loss, argnums=(0, 1)))(r, jnp.asarray(a))
    s = jnp.sum(r**2, 1, keepdims=True)
    drho = jnp.where(s <= a * a, 1.0, a / jnp.sqrt(s))  # rho'(s); d(0.5 rho)/dr = rho' r
    np.testing.assert_allclose(g_r, drho * r, rtol=1e-12)
    rho = lambda a: 0.5 * jnp.sum(ceres_huber_rho(np.asarray(s), a))
    h = 1e-6
    np.testing.assert_allclose(g_a, (rho(a + h) - rho(a - h)) / (2 * h), rtol=1e-6)


def _problem(z, weight):
    return Problem(jnp.asarray(z), jnp.asarray(TANGO_LANDMARKS), jnp.asarray(SPEED_K), None, jnp.asarray(weight))


def test_residuals_mask_and_cheirality():
    fold = make_fold(1, seed=0, outlier_rate=0.0)
    weight = np.ones(11)
    weight[3] = 0.0
    problem = _problem(fold["clean"][0], weight)
    R = quat_to_rotmat(jnp.asarray(fold["q_gt"][0]))
    y = jnp.concatenate([jnp.zeros(3), jnp.asarray(fold["t_gt"][0])])
    # Jitted (as in LMPE): op by op, these calls compile ~190 single-primitive programs.
    residuals = jax.jit(lambda y: robust_residuals(y, (problem, R, 1.0)))
    eu, ev = residuals(y)
    np.testing.assert_allclose(np.asarray(eu), 0, atol=1e-8)
    # Move the camera so that the landmarks are behind it: kept ones get the penalty,
    # the excluded one stays 0, and the Jacobian stays finite.
    y_behind = y.at[5].set(-1.0)
    eu, _ = residuals(y_behind)
    assert np.all(np.asarray(eu)[weight > 0] == PENALTY_PX) and float(eu[3]) == 0.0
    J = jax.jit(jax.jacfwd(residuals))(y_behind)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in J)


def test_lmpe_noiseless_exact_and_vmappable():
    fold = make_fold(4, seed=1, outlier_rate=0.0)
    rng = np.random.default_rng(2)
    q0 = fold["q_gt"] + 0.02 * rng.normal(size=(4, 4))
    q0 /= np.linalg.norm(q0, axis=1, keepdims=True)
    t0 = fold["t_gt"] * 1.03
    cfg = RefineConfig(max_lm_steps=50)
    f = jax.jit(
        jax.vmap(lambda q, t, z: lmpe(q, t, z, jnp.asarray(TANGO_LANDMARKS), jnp.asarray(SPEED_K), None,
                                      jnp.ones(11), jnp.asarray(5.0), cfg))
    )
    res = f(jnp.asarray(q0), jnp.asarray(t0), jnp.asarray(fold["clean"]))
    assert np.all(np.asarray(res.lm_converged))
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(res.q) * fold["q_gt"], 1)), 1, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.t), fold["t_gt"], rtol=1e-9)


@pytest.mark.slow  # ~25 s, mostly compilation; run with -m slow
def test_unrolled_lmpe_gradients_match_finite_differences():
    """Reverse-mode autodiff through every LM step, w.r.t. the 2D and 3D landmarks and
    delta, on one LMPE solve with most residuals in Huber's linear zone."""
    fold = make_fold(1, seed=12, outlier_rate=0.0, noise_px=1.5)
    cfg = RefineConfig(max_lm_steps=100, rtol=1e-12, atol=1e-12, adjoint="unrolled")
    w = jnp.asarray(np.random.default_rng(0).normal(size=7))

    def loss(theta):
        r = lmpe(jnp.asarray(fold["q_gt"][0]), jnp.asarray(fold["t_gt"][0] * 1.01), theta["z"], theta["X"],
                 jnp.asarray(SPEED_K), None, jnp.ones(11), theta["delta"], cfg)
        return jnp.sum(w[:4] * r.q) + jnp.sum(w[4:] * r.t)

    f = jax.jit(jax.value_and_grad(loss))
    theta = {"z": jnp.asarray(fold["points2d"][0]), "X": jnp.asarray(TANGO_LANDMARKS), "delta": jnp.asarray(1.0)}
    _, grads = f(theta)
    rng = np.random.default_rng(1)
    for name, h in {"z": 1e-3, "X": 1e-5, "delta": 1e-2}.items():
        v = jnp.asarray(rng.normal(size=np.shape(theta[name])))
        fd = (f({**theta, name: theta[name] + h * v})[0] - f({**theta, name: theta[name] - h * v})[0]) / (2 * h)
        assert abs(float(fd)) > 1e-6, name
        np.testing.assert_allclose(float(jnp.sum(grads[name] * v)), float(fd), rtol=1e-3, err_msg=name)


def _autodiff_residuals(y, args):
    """robust_residuals rebuilt from the public pieces, differentiated by plain autodiff."""
    problem, R_ref, a = args
    r, front = reprojection(rotvec_to_rotmat(y[:3]) @ R_ref, y[3:], problem)
    kept = problem.weight > 0
    sqrt_w = jnp.sqrt(jnp.where(kept, problem.weight, 1.0))
    e = huber_rescale(r[:, 0], r[:, 1], a)
    return tuple(jnp.where(kept & ~front, PENALTY_PX, jnp.where(kept, sqrt_w * ei, 0.0)) for ei in e)


# SPEED has no distortion: the distorted variant (~15 s) runs with -m slow.
@pytest.mark.parametrize("dist", [None, pytest.param((-0.2, 0.05, 1e-3, -2e-3, 0.01), marks=pytest.mark.slow)])
def test_closed_form_jacobian_is_autodiffs(dist):
    """The custom JVP (closed-form Jacobian in y, autodiff for the data) against autodiff of the
    same residual: first derivatives in y and in every input, and the second derivatives the
    implicit and unrolled adjoints take, at a rotation away from omega = 0, with points in
    both Huber zones, one excluded and one behind the camera."""
    fold = make_fold(1, seed=3, noise_px=3.0)
    rng = np.random.default_rng(0)
    R_ref = quat_to_rotmat(jnp.asarray(fold["q_gt"][0]))
    X = jnp.asarray(TANGO_LANDMARKS).at[4].set(-2 * fold["t_gt"][0, 2] * R_ref[2])  # at depth ~ -t_z
    weight = jnp.asarray(rng.uniform(0.2, 1.5, 11)).at[2].set(0.0)
    problem = Problem(jnp.asarray(fold["points2d"][0]), X, jnp.asarray(SPEED_K),
                      None if dist is None else jnp.asarray(dist), weight)
    args = (problem, R_ref, jnp.asarray(2.0))
    y = jnp.concatenate([jnp.asarray(rng.normal(size=3) * 2e-4), jnp.asarray(fold["t_gt"][0]) * 1.0001])
    r, front = reprojection(rotvec_to_rotmat(y[:3]) @ args[1], y[3:], problem)
    s = np.sum(np.asarray(r) ** 2, 1)
    assert not front[4] and np.any(s < 4.0) and np.any(s > 4.0)  # behind; both Huber zones

    def close(a, b):
        for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-10, atol=1e-10 * np.abs(v).max())

    def derivatives(f):  # jitted: op-by-op dispatch of these nested derivatives takes a minute
        loss = lambda y, args: 0.5 * sum(jnp.sum(e**2) for e in f(y, args))
        # The second derivatives are what the adjoints take: d/d(y, data) of the gradient in y.
        return jax.jit(lambda y, args: (
            f(y, args),
            jax.jacfwd(f, argnums=(0, 1))(y, args),
            jax.jacrev(f, argnums=(0, 1))(y, args),
            jax.jacfwd(jax.grad(loss), argnums=(0, 1))(y, args),
        ))(y, args)

    close(derivatives(robust_residuals), derivatives(_autodiff_residuals))


# (3, 1e-8) stops at the bound, (60, 1e-5) meets the tolerance first.
@pytest.mark.parametrize("max_steps, tol", [(3, 1e-8), (60, 1e-5)])
def test_unrolled_loop_is_optimistix_loop(max_steps, tol):
    """`_unrolled_lm` (the unrolled adjoint's scan) against optx.least_squares running the same
    solver: the same iterate, step count and outcome, whether the bound or the tolerance ends it."""
    fold = make_fold(1, seed=3, outlier_rate=0.1, noise_px=2.0)
    problem = _problem(fold["points2d"][0], np.ones(11))
    R = quat_to_rotmat(jnp.asarray(fold["q_gt"][0])) @ rotvec_to_rotmat(jnp.asarray([0.03, -0.02, 0.01]))
    y0 = jnp.concatenate([jnp.zeros(3), jnp.asarray(fold["t_gt"][0] * 1.05)])
    args = (problem, R, jnp.asarray(1.0))
    solver = _LevenbergMarquardt(rtol=tol, atol=tol)

    def reference():
        sol = optx.least_squares(robust_residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
        return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    ref = jax.jit(reference)()
    ours = jax.jit(lambda: _unrolled_lm(solver, y0, args, max_steps))()
    np.testing.assert_allclose(np.asarray(ours[0]), np.asarray(ref[0]), rtol=1e-12, atol=1e-12)
    assert (bool(ours[1]), int(ours[2])) == (bool(ref[1]), int(ref[2]))
    assert (int(ref[2]) == max_steps and not ref[1]) if max_steps == 3 else (ref[1] and int(ref[2]) < max_steps)


def test_own_levenberg_marquardt_is_optimistix_step_for_step():
    """lmpe's LM against optx.LevenbergMarquardt (QR) on the robust residuals of a noisy image
    with a gross outlier, from a perturbed pose, at the default bound (3 steps): the same
    iterate, step count and outcome."""
    max_steps = RefineConfig().max_lm_steps
    fold = make_fold(1, seed=3, outlier_rate=0.1, noise_px=2.0)
    problem = _problem(fold["points2d"][0], np.ones(11))
    R = quat_to_rotmat(jnp.asarray(fold["q_gt"][0])) @ rotvec_to_rotmat(jnp.asarray([0.03, -0.02, 0.01]))
    y0 = jnp.concatenate([jnp.zeros(3), jnp.asarray(fold["t_gt"][0] * 1.05)])
    args = (problem, R, jnp.asarray(1.0))

    def solve(solver):
        sol = optx.least_squares(robust_residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
        return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    ours = jax.jit(lambda: solve(_LevenbergMarquardt(rtol=1e-8, atol=1e-8)))()
    ref = jax.jit(lambda: solve(optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)))()
    assert float(jnp.max(jnp.abs(ours[0] - y0))) > 1e-4  # it moved
    np.testing.assert_allclose(np.asarray(ours[0]), np.asarray(ref[0]), rtol=1e-9, atol=1e-12)
    assert int(ours[1]) == int(ref[1]) and bool(ours[2]) == bool(ref[2])
