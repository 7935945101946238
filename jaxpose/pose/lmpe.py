"""LMPE: Levenberg-Marquardt on the Huber-robustified reprojection error (paper eq. 3-5).

    min_T  sum_i w_i L_delta(||z_i - pi_T(x_i)||),   kept landmarks in front of the camera.

Robust loss. A least-squares solver minimises 0.5 ||e||^2, so each point's 2-vector residual
r_i is rescaled to e_i = sqrt(rho(s_i) / s_i) r_i with s_i = ||r_i||^2 and rho Ceres'
HuberLoss(a): rho(s) = s for s <= a^2, 2 a sqrt(s) - a^2 otherwise. Then 0.5 ||e_i||^2 =
0.5 rho(s_i) = L_a(||r_i||) exactly: the objective, hence its minimiser and its optimality
condition (which the implicit adjoint differentiates), are Ceres' own. IRLS would need an
outer loop of re-weighted solves around `optx.least_squares` (and its implicit adjoint
would differentiate frozen weights, not the Huber minimiser), and the scalar form
sqrt(2 L(||r||)) is not differentiable at r = 0; the rescaled 2-vector is r itself in the
quadratic zone and C^1 across ||r|| = a.

Its Gauss-Newton matrix overstates the curvature of the linear zone, so LM converges only
linearly there. A custom JVP with the true curvature is no way out: autodiff (both adjoints)
would then differentiate that JVP instead of the loss, and the gradients would be wrong. (The
custom JVP that `robust_residuals` has is its exact Jacobian in closed form, for speed.)

Pose parameters: y = (omega, t) with R = exp(omega) R_ref, omega a rotation vector in the
camera frame about the round's starting rotation R_ref: minimal and far from the rotation
vector's singularity at |omega| = 2 pi.

Cheirality: a kept landmark at depth <= MIN_DEPTH gets the residual PENALTY_PX in both
coordinates, more than any pose with all kept landmarks in front costs, so the trust region
rejects the step and shrinks. Depths are clamped before dividing, so the Jacobian stays finite.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from jaxpose.geometry import (
    distort_xy,
    quat_to_rotmat,
    rotmat_to_quat,
    rotvec_to_rotmat,
)
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.normal_cholesky import cho_solve_entries, cholesky_entries

MIN_DEPTH = 1e-6
PENALTY_PX = 1e6


class Problem(NamedTuple):
    """One image's correspondences. ``weight`` is 0 for excluded points (static shapes)."""

    points2d: Float[Array, "n 2"]
    points3d: Float[Array, "n 3"]
    K: Float[Array, "3 3"]
    dist: Float[Array, 5] | None  # None: no distortion (a static fast path)
    weight: Float[Array, " n"]


class LMPEResult(NamedTuple):
    q: Float[Array, "*b 4"]
    t: Float[Array, "*b 3"]
    lm_converged: Bool[Array, "*b"]
    num_steps: Int[Array, "*b"]


def huber_factor(sq_norm: Float[Array, "*n"], a: Float[Array, ""]) -> Float[Array, "*n"]:
    """sqrt(rho(s) / s) for Ceres' HuberLoss(a); 1 in the quadratic zone s <= a^2."""
    outer = sq_norm > a * a
    u = a / jnp.sqrt(jnp.where(outer, sq_norm, a * a))
    return jnp.where(outer, jnp.sqrt(u * (2.0 - u)), 1.0)


# The residual is written per coordinate, (n,) arrays rather than (n, 2) or (n, 3), and so is
# its Jacobian, entry by entry: XLA's CPU code for elementwise work over (batch, n) arrays is
# several times faster than for tiny minor axes or batched tiny matrix products.


def huber_rescale(ru: Float[Array, " n"], rv: Float[Array, " n"], a: Float[Array, ""]):
    """e with ||e||^2 = rho(||r||^2) (HuberLoss(a)), along r; see the module docstring."""
    f = huber_factor(ru * ru + rv * rv, a)
    return f * ru, f * rv


def _huber_jacobian(ru: Float[Array, " n"], rv: Float[Array, " n"], a: Float[Array, ""]):
    """de/dr of `huber_rescale` as [[H00, H01], [H01, H11]]: f I + h r r^T with h = 2 f'(s).

    Outside the quadratic zone f^2 = u (2 - u) with u = a / sqrt(s), so
    2 f f' = (2 - 2 u) du/ds = -u (1 - u) / s and h = -u (1 - u) / (s f); inside, h = 0."""
    s = ru * ru + rv * rv
    outer = s > a * a
    s_safe = jnp.where(outer, s, a * a)
    u = a / jnp.sqrt(s_safe)
    f = jnp.where(outer, jnp.sqrt(u * (2.0 - u)), 1.0)
    h = jnp.where(outer, -u * (1.0 - u) / (s_safe * f), 0.0)
    return f, [[f + h * ru * ru, h * ru * rv], [h * ru * rv, f + h * rv * rv]]


def _matmul(A: list[list], B: list[list]) -> list[list]:
    """Product of small matrices held entry by entry (each entry an array over the points)."""
    return [[functools.reduce(operator.add, (a * b for a, b in zip(row, col))) for col in zip(*B)] for row in A]


def _rotate(R: Float[Array, "3 3"], X: Float[Array, "n 3"]) -> list:
    """R X as its x, y and z components."""
    return [X[:, 0] * R[i, 0] + X[:, 1] * R[i, 1] + X[:, 2] * R[i, 2] for i in range(3)]


def _camera_points(R: Float[Array, "3 3"], t: Float[Array, 3], X: Float[Array, "n 3"]) -> list:
    return [p + t[i] for i, p in enumerate(_rotate(R, X))]


def _residual_uv(P: list, problem: Problem):
    """(z - pi(P)) as u and v components, whether each point is in front, the (clamped)
    depth d, and d * d(ru, rv)/dP as a 2 x 3 matrix entry by entry (dead code where unused)."""
    front = P[2] > MIN_DEPTH
    depth = jnp.where(front, P[2], 1.0)
    xn, yn = P[0] / depth, P[1] / depth
    K = problem.K
    # A = d(pixels)/d(xn, yn) = K[:2, :2] D, D the Jacobian of the distortion (by autodiff:
    # two tangents through a polynomial of two variables, exact).
    if problem.dist is None:
        xd, yd, D = xn, yn, [[1.0, 0.0], [0.0, 1.0]]
    else:
        one = jnp.ones_like(xn)
        (xd, yd), (dxd_dx, dyd_dx) = jax.jvp(lambda x: distort_xy(x, yn, problem.dist), (xn,), (one,))
        _, (dxd_dy, dyd_dy) = jax.jvp(lambda y: distort_xy(xn, y, problem.dist), (yn,), (one,))
        D = [[dxd_dx, dxd_dy], [dyd_dx, dyd_dy]]
    ru = problem.points2d[:, 0] - (K[0, 0] * xd + K[0, 1] * yd + K[0, 2])
    rv = problem.points2d[:, 1] - (K[1, 1] * yd + K[1, 2])
    A = _matmul([[K[0, 0], K[0, 1]], [0.0, K[1, 1]]], D)
    # d(xn, yn)/dP = [[1, 0, -xn], [0, 1, -yn]] / d; r = z - pixels.
    depth_dr_dP = [[-A[i][0], -A[i][1], A[i][0] * xn + A[i][1] * yn] for i in range(2)]
    return ru, rv, front, depth, depth_dr_dP


def reprojection(
    R: Float[Array, "3 3"], t: Float[Array, 3], problem: Problem
) -> tuple[Float[Array, "n 2"], Bool[Array, " n"]]:
    """Pixel residuals z_i - pi_T(x_i) and whether each point is in front of the camera."""
    ru, rv, front, _, _ = _residual_uv(_camera_points(R, t, problem.points3d), problem)
    return jnp.stack([ru, rv], axis=-1), front


def _pose(y: Float[Array, 6], R_ref: Float[Array, "3 3"]):
    return rotvec_to_rotmat(y[:3]) @ R_ref, y[3:]


def _linearise(y: Float[Array, 6], args):
    """The pieces both Jacobians are built from: the raw residuals (ru, rv), whether each
    point is in front, its (clamped) depth d, d * dr/dP (2 x 3, entry by entry), dP/domega
    (3 columns of 3 components), which points are kept and the square roots of their weights."""
    problem, R_ref, _ = args
    rotation = lambda w: rotvec_to_rotmat(w) @ R_ref
    R, t = rotation(y[:3]), y[3:]
    dR = jax.jacfwd(rotation)(y[:3])  # dR[i, j, k] = dR_ij / domega_k
    X = problem.points3d
    ru, rv, front, depth, depth_dr_dP = _residual_uv(_camera_points(R, t, X), problem)
    kept = problem.weight > 0
    sqrt_w = jnp.sqrt(jnp.where(kept, problem.weight, 1.0))
    dP_domega = [_rotate(dR[:, :, k], X) for k in range(3)]
    return ru, rv, front, depth, depth_dr_dP, dP_domega, kept, sqrt_w


def _residuals_and_jacobian(y: Float[Array, 6], args):
    """The robust residuals (eu, ev) and their Jacobian in y, each a list of 6 (n,) columns.

    Closed form through the chain y -> P = exp(omega) R_ref X + t -> r -> e, exact (so the
    adjoints, which differentiate it again, stay exact); only dR/domega, a 3 x 3 x 3 array per
    image, is by autodiff of Rodrigues' formula."""
    ru, rv, front, depth, depth_dr_dP, dP_domega, kept, sqrt_w = _linearise(y, args)
    f, de_dr = _huber_jacobian(ru, rv, args[2])
    behind = kept & ~front
    penalty = jnp.asarray(PENALTY_PX, ru.dtype)
    e = tuple(jnp.where(behind, penalty, jnp.where(kept, sqrt_w * f * r, 0.0)) for r in (ru, rv))
    # Rows of points that are excluded or carry the (constant) penalty are 0.
    row_scale = jnp.where(kept & front, sqrt_w, 0.0)
    depth_de_dP = [[row_scale * d for d in row] for row in _matmul(de_dr, depth_dr_dP)]
    depth_de_domega = _matmul(depth_de_dP, [list(col) for col in zip(*dP_domega)])
    # Each entry ends in the division by the depth on purpose: XLA:CPU duplicates cheap
    # elementwise producers into every consumer, and J has ~30 in an LM step (the trust
    # region's selects, the carried states, the normal matrix), which recomputed the whole
    # chain each time; it does not duplicate a division, so J is formed once.
    return e, tuple([d / depth for d in depth_de_domega[i] + depth_de_dP[i]] for i in range(2))


@jax.custom_jvp
def robust_residuals(y: Float[Array, 6], args) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
    """The per-coordinate residuals e that LM squares (module docstring), with the closed-form
    Jacobian as its JVP: LM linearises it at every step, and that Jacobian, formed by
    autodiff with 6 tangents through every per-point operation, was the bulk of the work."""
    return _residuals_and_jacobian(y, args)[0]


@functools.partial(robust_residuals.defjvp, symbolic_zeros=True)
def _robust_residuals_jvp(primals, tangents):
    y, args = primals
    y_dot, args_dot = tangents
    e, J = _residuals_and_jacobian(y, args)
    if isinstance(y_dot, SymbolicZero):
        e_dot = [jnp.zeros_like(ei) for ei in e]
    else:
        e_dot = [functools.reduce(operator.add, (Jk * y_dot[k] for k, Jk in enumerate(Ji))) for Ji in J]
    # Tangents of the data (points, K, weights, R_ref, a) come only from the adjoints: autodiff.
    leaves, treedef = jax.tree.flatten(args_dot, is_leaf=lambda x: isinstance(x, SymbolicZero))
    if not all(isinstance(leaf, SymbolicZero) for leaf in leaves):
        leaves = [jnp.zeros(x.shape, x.dtype) if isinstance(x, SymbolicZero) else x for x in leaves]
        _, e_dot_args = jax.jvp(
            lambda args: _residuals_and_jacobian(y, args)[0], (args,), (jax.tree.unflatten(treedef, leaves),)
        )
        e_dot = [u + v for u, v in zip(e_dot, e_dot_args)]
    return e, tuple(e_dot)


def _tolerances(config: RefineConfig, dtype) -> tuple[float, float]:
    # Tolerances below the dtype's resolution could never be met: float32 would never converge.
    floor = 10 * float(jnp.finfo(dtype).eps)
    return max(config.rtol, floor), max(config.atol, floor)


def _symmetric(upper: dict) -> Float[Array, "6 6"]:
    """The symmetric 6 x 6 matrix of its upper triangle's entries, {(k, m): entry} for k <= m:
    21 reductions over the points instead of 36."""
    return jnp.stack([jnp.stack([upper[min(k, m), max(k, m)] for m in range(6)]) for k in range(6)])


def _newton_system(y: Float[Array, 6], args) -> tuple[Float[Array, 6], Float[Array, "6 6"]]:
    """Gradient and curvature of the round's objective 0.5 sum_i w_i rho(s_i): g = sum w rho' J^T r
    and H = sum w J^T (rho' I + 2 rho'' r r^T) J with J = dr_i/dy (Ceres' robust-loss curvature,
    which the rescaled residuals' Gauss-Newton matrix overstates in the linear zone; the
    projection's own second derivative is left out, as in Gauss-Newton)."""
    ru, rv, front, depth, depth_dr_dP, dP_domega, kept, sqrt_w = _linearise(y, args)
    a = args[2]
    s = ru * ru + rv * rv
    outer = s > a * a
    root = jnp.sqrt(jnp.where(outer, s, a * a))
    rho1 = jnp.where(outer, a / root, 1.0)
    rho2 = jnp.where(outer, -0.5 * a / (root * root * root), 0.0)
    w = jnp.where(kept & front, sqrt_w * sqrt_w, 0.0)
    depth_dr_domega = _matmul(depth_dr_dP, [list(col) for col in zip(*dP_domega)])
    J = [[d / depth for d in depth_dr_domega[i] + depth_dr_dP[i]] for i in range(2)]  # J[c][k]
    g = jnp.stack([jnp.sum(w * rho1 * (ru * J[0][k] + rv * J[1][k])) for k in range(6)])
    rJ = [ru * J[0][k] + rv * J[1][k] for k in range(6)]
    H = _symmetric({
        (k, m): jnp.sum(w * (rho1 * (J[0][k] * J[0][m] + J[1][k] * J[1][m]) + 2 * rho2 * rJ[k] * rJ[m]))
        for k in range(6) for m in range(k, 6)
    })
    return g, H


def _robust_loss(y: Float[Array, 6], args) -> Float[Array, ""]:
    eu, ev = robust_residuals(y, args)
    return 0.5 * jnp.sum(eu * eu + ev * ev)


# Step lengths a polishing step tries along the Newton direction, longest first: the
# curvature model is exact only where no residual crosses the Huber kink along the step.
POLISH_STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125)


def polish(y0: Float[Array, 6], args, config: RefineConfig) -> tuple[Float[Array, 6], Bool[Array, ""]]:
    """Newton steps with the robust loss's curvature (`_newton_system`) from y0, each the
    longest of POLISH_STEP_LENGTHS that lowers the loss, until a step is within LM's
    tolerance (then converged is True) or none lowers it, at most ``config.polish_steps``.
    The final round's LM starts from here: it converges linearly in the Huber loss's linear
    zone (module docstring), these steps about quadratically. With the implicit adjoint the
    start of a solve carries no derivative, so the steps are a while loop outside autodiff;
    unrolled, a fixed number of steps (the later ones no-ops) that autodiff goes through."""
    rtol, atol = _tolerances(config, y0.dtype)
    lengths = jnp.asarray(POLISH_STEP_LENGTHS, y0.dtype)

    def step(carry):
        y, loss, converged, stuck, k = carry
        g, H = _newton_system(y, args)
        d = -cho_solve_entries(cholesky_entries(H), g)
        d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
        losses = jax.vmap(lambda s: _robust_loss(y + s * d, args))(lengths)
        lower = losses < loss
        best = jnp.argmax(lower)
        s = lengths[best]
        done = converged | stuck
        small = jnp.all(jnp.abs(s * d) <= atol + rtol * jnp.abs(y))
        move = ~done & jnp.any(lower)
        y, loss = jnp.where(move, y + s * d, y), jnp.where(move, losses[best], loss)
        return y, loss, converged | (~stuck & small), stuck | ~jnp.any(lower), k + 1

    # The loss at the current point is carried: the accepted step's line-search value.
    start = lambda args: (y0, _robust_loss(y0, args), jnp.asarray(False), jnp.asarray(False), jnp.asarray(0))
    if config.adjoint == "implicit":
        args = jax.lax.stop_gradient(args)
        y, _, converged, _, _ = jax.lax.while_loop(
            lambda c: ~(c[2] | c[3]) & (c[4] < config.polish_steps), step, jax.lax.stop_gradient(start(args))
        )
    else:
        y, _, converged, _, _ = jax.lax.fori_loop(0, config.polish_steps, lambda _, c: step(c), start(args))
    return y, converged


def _gram(J: tuple[list, list], e: tuple) -> tuple[Float[Array, "6 6"], Float[Array, 6]]:
    """J^T J (its upper triangle summed, mirrored) and J^T e of the residuals e and their
    Jacobian J (per coordinate, 6 columns of (n,) arrays each): reductions over the points,
    which XLA runs as elementwise work across the batch, unlike a batched (2n x 6) product."""
    dot = lambda a, b: jnp.sum(a[0] * b[0] + a[1] * b[1])
    cols = [[J[c][k] for c in range(2)] for k in range(6)]
    G = _symmetric({(k, m): dot(cols[k], cols[m]) for k in range(6) for m in range(k, 6)})
    return G, jnp.stack([dot(cols[k], e) for k in range(6)])


class _LMState(NamedTuple):
    first_step: Bool[Array, ""]
    y_eval: Float[Array, 6]  # the point this step evaluates
    step_size: Float[Array, ""]  # the trust region's; the damping is its inverse
    e: tuple[Float[Array, " n"], Float[Array, " n"]]  # residuals at y, the last accepted point
    loss: Float[Array, ""]  # 0.5 ||e||^2
    G: Float[Array, "6 6"]  # J^T J at y
    g: Float[Array, 6]  # J^T e at y
    terminate: Bool[Array, ""]


class _LevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """optx.LevenbergMarquardt(rtol, atol) with max_norm and the normal equations, step for
    step (the same damping, ClassicalTrustRegion's acceptance and step-size rule, Cauchy
    termination), for `robust_residuals`: it takes the closed-form Jacobian and builds
    J^T J and J^T e once per accepted point (`_gram`), and predicts a step's reduction from
    them, g.d + 0.5 d^T G d, instead of re-applying J. optimistix's keeps J as a linear
    function, materialises [J; sqrt(lambda) I] for the solve and multiplies it out as a
    batched (2n + 6) x 6 product each step, and carries two copies of the linearisation:
    ~2x the time per step under vmap on CPU. `optx.least_squares` runs it for the implicit
    adjoint (optimistix's own: it differentiates the optimality condition of
    `robust_residuals`, not the solver); `_unrolled_lm` runs the same steps for the other."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm  # the termination's (written out in `step`)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        e = tuple(jnp.zeros(s.shape, s.dtype) for s in f_struct)
        zero = jnp.zeros((), y.dtype)
        return _LMState(jnp.array(True), y, jnp.array(1.0), e, zero, jnp.zeros((6, 6), y.dtype),
                        jnp.zeros(6, y.dtype), jnp.array(False))

    def step(self, fn, y, args, options, state: _LMState, tags):
        e_eval, J_eval = _residuals_and_jacobian(state.y_eval, args)
        loss_eval = 0.5 * jnp.sum(e_eval[0] ** 2 + e_eval[1] ** 2)
        y_diff = state.y_eval - y
        predicted = state.g @ y_diff + 0.5 * y_diff @ (state.G @ y_diff)
        change = loss_eval - state.loss
        accept = (change <= 0.01 * predicted) | state.first_step
        good = (change < 0.99 * predicted) & (predicted < 0) & ~state.first_step
        step_size = jnp.where(accept, jnp.where(good, 3.5, 1.0), 0.25) * state.step_size
        G_eval, g_eval = _gram(J_eval, e_eval)
        f_diff = [u - v for u, v in zip(e_eval, state.e)]
        y_small = jnp.max(jnp.abs(y_diff) / (self.atol + self.rtol * jnp.abs(state.y_eval))) < 1
        f_scaled = [jnp.abs(d) / (self.atol + self.rtol * jnp.abs(u)) for d, u in zip(f_diff, e_eval)]
        f_small = jnp.max(jnp.maximum(*f_scaled)) < 1
        pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, old)
        y, e, loss, G, g = pick((state.y_eval, e_eval, loss_eval, G_eval, g_eval),
                                (y, state.e, state.loss, state.G, state.g))
        # The damped step (G + lambda I) d = -g, lambda = 1 / step_size (optimistix's
        # damped_newton_step).
        big = step_size > jnp.finfo(step_size.dtype).eps
        damping = jnp.where(big, 1 / jnp.where(big, step_size, 1), jnp.finfo(step_size.dtype).max).astype(y.dtype)
        d = -cho_solve_entries(cholesky_entries(G + damping * jnp.eye(6, dtype=y.dtype)), g)
        new = _LMState(jnp.array(False), y + d, step_size, e, loss, G, g, accept & y_small & f_small)
        return y, new, None

    def terminate(self, fn, y, args, options, state: _LMState, tags):
        return state.terminate, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def solve_round(
    R0: Float[Array, "3 3"],
    t0: Float[Array, 3],
    problem: Problem,
    a: Float[Array, ""],
    config: RefineConfig,
    polished: bool | Bool[Array, ""] = False,
) -> tuple[Float[Array, "3 3"], Float[Array, 3], Bool[Array, ""], Int[Array, ""]]:
    """One LMPE solve from (R0, t0) with Huber scale ``a``: (R, t, converged, LM steps);
    ``polished``: LM starts from `polish`'s point instead (converged if either met LM's
    tolerance). A traced ``polished`` (SA-LMPE's round index in a scan) polishes under
    ``lax.cond``."""
    rtol, atol = _tolerances(config, t0.dtype)
    # Normal equations + Cholesky, unrolled (normal_cholesky): several times faster under
    # vmap on CPU than QR, and J^T J of a pose with the damping added is well conditioned.
    solver = _LevenbergMarquardt(rtol=rtol, atol=atol)
    y0 = jnp.concatenate([jnp.zeros(3, t0.dtype), t0])
    args = (problem, R0, a)
    polished_ok = jnp.asarray(False)
    if config.polish_steps == 0:
        # Nothing to polish, and no cond: a derivative linearises both of its branches (the
        # schedule tuning's gradient without polish: 58 -> 21 s of tracing).
        polished = False
    if polished is True:
        y0, polished_ok = polish(y0, args, config)
    elif polished is not False:
        y0, polished_ok = jax.lax.cond(
            polished, lambda y, args: polish(y, args, config), lambda y, args: (y, polished_ok), y0, args
        )
    if config.adjoint == "implicit":
        sol = optx.least_squares(
            robust_residuals, solver, y0, args=args, max_steps=config.max_lm_steps,
            adjoint=optx.ImplicitAdjoint(), throw=False,
        )
        y, met, num_steps = sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]
    else:
        y, met, num_steps = _unrolled_lm(solver, y0, args, config.max_lm_steps)
    R, t = _pose(y, R0)
    # LM only tests convergence on an accepted step, and from an already converged start
    # (a later round with the same delta and mask) float noise in the loss rejects every
    # step: a solve that stayed within tolerance of its start has converged as well.
    settled = jnp.all(jnp.abs(y - y0) <= atol + rtol * jnp.abs(y0))
    return R, t, met | settled | polished_ok, num_steps


def _unrolled_lm(solver: _LevenbergMarquardt, y0: Float[Array, 6], args, max_steps: int):
    """optimistix's loop for the unrolled adjoint, written as a scan of ``max_steps`` steps
    (those after termination no-ops), which reverse-mode autodiff goes through directly:
    the same iterates, and its checkpointed while loop cost ~15 s of tracing per program.
    Returns (y, terminated, steps taken)."""
    f_struct = jax.eval_shape(robust_residuals, y0, args)
    state = solver.init(robust_residuals, y0, args, {}, f_struct, None, frozenset())

    def step(carry, _):
        y, state, n = carry
        y_new, state_new, _ = solver.step(robust_residuals, y, args, {}, state, frozenset())
        done = state.terminate
        keep = lambda new, old: jnp.where(done, old, new)
        return (keep(y_new, y), jax.tree.map(keep, state_new, state), n + jnp.where(done, 0, 1)), None

    (y, state, n), _ = jax.lax.scan(step, (y0, state, jnp.asarray(0)), length=max_steps)
    return y, state.terminate, n


def huber_scale(delta: Float[Array, ""], config: RefineConfig) -> Float[Array, ""]:
    """Ceres' HuberLoss parameter for the paper's delta (see RefineConfig.huber_scale)."""
    return delta * delta if config.huber_scale == "delta_squared" else delta


def lmpe(
    q0: Float[Array, 4],
    t0: Float[Array, 3],
    points2d: Float[Array, "n 2"],
    points3d: Float[Array, "n 3"],
    K: Float[Array, "3 3"],
    dist: Float[Array, 5] | None,
    weight: Float[Array, " n"],
    delta: Float[Array, ""],
    config: RefineConfig = RefineConfig(),
) -> LMPEResult:
    """One image's LMPE from the SPEED pose (q0, t0); ``weight`` 0 excludes a point.

    Inputs must be finite (SA-LMPE screens them); vmap it for a batch.
    """
    problem = Problem(points2d, points3d, K, dist, weight)
    R, t, ok, steps = solve_round(quat_to_rotmat(q0), t0, problem, huber_scale(delta, config), config)
    return LMPEResult(rotmat_to_quat(R), t, ok, steps)


def pose_std(R: Float[Array, "3 3"], t: Float[Array, 3], problem: Problem) -> Float[Array, 6]:
    """Standard deviations of the pose from the Gauss-Newton Hessian, sigma^2 (J^T J)^-1.

    Rotation about the camera axes in degrees, then translation in metres; sigma^2 from the
    raw residuals of the points with weight > 0, over 2 n - 6 degrees of freedom. inf where
    the pose is not determined (n < 4 or a singular Hessian). Not differentiable.
    """
    R, t, problem = jax.lax.stop_gradient((R, t, problem))
    kept = problem.weight > 0

    def residuals(d):
        r, _ = reprojection(rotvec_to_rotmat(d[:3]) @ R, t + d[3:], problem)
        return jnp.where(kept[:, None], r, 0.0)

    d0 = jnp.zeros(6, t.dtype)
    J = jax.jacfwd(residuals)(d0).reshape(-1, 6)
    r = residuals(d0)
    n = jnp.sum(kept)
    sigma2 = jnp.sum(r * r) / jnp.maximum(2 * n - 6, 1)
    # diag((J^T J)^-1) by the unrolled Cholesky factor, not jnp.linalg.inv: LAPACK's batched
    # getrf splits its batch over XLA's CPU thread pool and blocks on it, which deadlocks when
    # several devices of one host run it at once from that pool (SA-LMPE over a mesh hung).
    L = cholesky_entries(J.T @ J)
    var = sigma2 * jnp.stack([cho_solve_entries(L, e)[i] for i, e in enumerate(jnp.eye(6, dtype=t.dtype))])
    ok = (n >= 4) & jnp.all(jnp.isfinite(var)) & jnp.all(var >= 0)
    std = jnp.sqrt(jnp.where(ok, var, 1.0)) * jnp.array([180 / jnp.pi] * 3 + [1.0] * 3, t.dtype)
    return jnp.where(ok, std, jnp.inf)
