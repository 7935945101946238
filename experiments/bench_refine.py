"""Benchmark SA-LMPE (jaxpose, batched) against per-image refiners on fold-sized sets.

    python -m experiments.bench_refine [--n 2000] [--repeats 5] [--check-n 200] [--skip-ceres]

One run: synthetic correspondences like predicted landmarks (noise growing with range, a
few percent gross outliers with low confidence), RANSAC PnP initial poses, then
  * jaxpose SA-LMPE, compile timed apart, an untimed warm-up call, then warm runs (median of
    --repeats);
  * with --devices N, the same over N local devices (jaxpose.pose.sharded; on a CPU, N host
    devices sharing its cores), and its largest pose difference from the one-device run;
  * the same schedule image by image with COLMAP's Ceres refiner
    (pycolmap.refine_absolute_pose, loss scale set to the round's Huber scale);
  * OpenCV solvePnPRefineLM per image on the initial pose's inliers (< ransac_reproj_px);
  * scipy least_squares(loss="huber", f_scale=delta_min) per image (per-coordinate Huber);
  * the cost of bounding LM steps per round (--steps-sweep) and of the final round's
    polishing steps (--polish-sweep), with the share of valid poses and converged final rounds;
  * correctness on --check-n images against a paper-faithful Ceres SA-LMPE (pyceres, one
    residual block per landmark with HuberLoss(delta)): the same poses to 1e-6 relative.
Prints a table; the last stdout line is a JSON summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

from experiments.cli import parse_args
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.geometry import Camera
from jaxpose.geometry.host import project_np, quat_to_rotmat_np
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.sharded import host_device_flag

SPEED_K = Camera.speed().K


def make_fold(
    n: int,
    seed: int = 0,
    outlier_rate: float = 0.03,
    noise_px: float = 0.5,
    noise_range_m: float = 10.0,
    range_m: tuple[float, float] = (4.0, 25.0),
) -> dict:
    """n images of the Tango landmarks: uniform random attitudes, range uniform in
    ``range_m``, centred anywhere in the middle of the 1920 x 1200 image. Noise sigma
    ``noise_px * (1 + range / noise_range_m)``; each landmark is a gross outlier (20-150 px
    off) with probability ``outlier_rate``. Confidences: inliers U(0.6, 1), outliers U(0.05, 0.7)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    z = rng.uniform(*range_m, n)
    u, v = rng.uniform(400, 1520, n), rng.uniform(300, 900, n)
    t = np.stack([(u - SPEED_K[0, 2]) / SPEED_K[0, 0] * z, (v - SPEED_K[1, 2]) / SPEED_K[1, 1] * z, z], -1)
    clean = project_np(q, t, TANGO_LANDMARKS, SPEED_K)
    sigma = noise_px * (1 + z / noise_range_m)
    noisy = clean + rng.normal(size=clean.shape) * sigma[:, None, None]
    outlier = rng.random(clean.shape[:2]) < outlier_rate
    angle = rng.uniform(0, 2 * np.pi, outlier.shape)
    radius = rng.uniform(20, 150, outlier.shape)
    offset = np.stack([np.cos(angle), np.sin(angle)], -1) * radius[..., None]
    points2d = np.where(outlier[..., None], noisy + offset, noisy)
    confidence = np.where(outlier, rng.uniform(0.05, 0.7, outlier.shape), rng.uniform(0.6, 1.0, outlier.shape))
    return {
        "points2d": points2d,
        "points3d": TANGO_LANDMARKS.copy(),
        "K": SPEED_K.copy(),
        "confidence": confidence,
        "q_gt": q,
        "t_gt": t,
        "clean": clean,
        "outlier": outlier,
    }


# --- Algorithm 1 image by image, around any per-image LMPE -------------------------------


def loss_scale(delta: float, config: RefineConfig) -> float:
    return delta * delta if config.huber_scale == "delta_squared" else delta


def numpy_salmpe(
    refine: Callable, points2d, points3d, K, q0, t0, confidence, config: RefineConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Algorithm 1 per image with ``refine(q, t, z, X, kept, a) -> (q, t)`` as LMPE (Huber
    scale ``a``), under jaxpose.pose.salmpe's rules (removals leaving < 4 points are not made)."""
    q_out, t_out = np.array(q0, dtype=np.float64), np.array(t0, dtype=np.float64)
    kept_out = np.zeros(points2d.shape[:2], bool)
    for b in range(len(points2d)):
        q, t = q_out[b], t_out[b]
        depth = (points3d @ quat_to_rotmat_np(q).T + t)[:, 2]
        kept = np.all(np.isfinite(points2d[b]), -1) & (depth > 0)
        if kept.sum() < 4:
            continue
        droppable = confidence[b] < config.gate_confidence if config.confidence_gate else np.ones_like(kept)
        delta, eps = config.delta0, config.eps0
        for _ in range(config.t_max):
            q, t = refine(q, t, points2d[b], points3d, kept, loss_scale(delta, config))
            r = np.linalg.norm(points2d[b] - project_np(q, t, points3d, K), axis=-1)
            new = kept & ~(droppable & (r > eps))
            kept = new if new.sum() >= 4 else kept
            delta = max(config.delta_min, config.lambda_delta * delta)
            eps = max(config.eps_min, config.lambda_eps * eps)
        q_out[b], t_out[b], kept_out[b] = q, t, kept
    return q_out, t_out, kept_out


def colmap_refiner(K: np.ndarray, width: int = 1920, height: int = 1200) -> Callable:
    """LMPE by pycolmap.refine_absolute_pose (pycolmap 4.x: Rigid3d cam_from_world, xyzw)."""
    import pycolmap

    camera = pycolmap.Camera(
        model="PINHOLE", width=width, height=height, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )

    def refine(q, t, z, X, kept, a):
        options = pycolmap.AbsolutePoseRefinementOptions()
        options.loss_function_scale = a
        options.gradient_tolerance = 1e-10  # the default 1.0 stops long before convergence
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q[1:], q[0]]), t)
        out = pycolmap.refine_absolute_pose(pose, z, X, kept, camera, options)
        if out is None:
            return q, t
        xyzw = np.asarray(out["cam_from_world"].rotation.quat)
        return np.r_[xyzw[3], xyzw[:3]], np.asarray(out["cam_from_world"].translation)

    return refine


def ceres_huber_refiner(K: np.ndarray) -> Callable:
    """The paper's LMPE in Ceres (pyceres): one residual block per landmark with
    HuberLoss(a), quaternion manifold, tolerances far below the check's 1e-6."""
    import pyceres

    class Reprojection(pyceres.CostFunction):
        def __init__(self, z, X):
            pyceres.CostFunction.__init__(self)
            self.set_num_residuals(2)
            self.set_parameter_block_sizes([4, 3])
            self.z, self.X = z, X

        def Evaluate(self, parameters, residuals, jacobians):
            (w, *v), t = parameters[0], parameters[1]
            v, X = np.asarray(v), self.X
            # R(q) X = (w^2 - v.v) X + 2 v (v.X) + 2 w v x X, exact for the unit q the manifold keeps.
            p = (w * w - v @ v) * X + 2 * v * (v @ X) + 2 * w * np.cross(v, X) + t
            fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
            residuals[0] = (fx * p[0] + s * p[1]) / p[2] + cx - self.z[0]
            residuals[1] = fy * p[1] / p[2] + cy - self.z[1]
            if jacobians is not None:
                d_uv_p = np.array(
                    [[fx, s, -(fx * p[0] + s * p[1]) / p[2]], [0.0, fy, -fy * p[1] / p[2]]]
                ) / p[2]
                if jacobians[0] is not None:
                    Xx = np.array([[0, -X[2], X[1]], [X[2], 0, -X[0]], [-X[1], X[0], 0]])
                    d_p_w = 2 * (w * X + np.cross(v, X))
                    d_p_v = 2 * ((v @ X) * np.eye(3) + np.outer(v, X) - np.outer(X, v) - w * Xx)
                    jacobians[0][:] = (d_uv_p @ np.column_stack([d_p_w, d_p_v])).ravel()
                if jacobians[1] is not None:
                    jacobians[1][:] = d_uv_p.ravel()
            return True

    options = pyceres.SolverOptions()
    options.linear_solver_type = pyceres.LinearSolverType.DENSE_QR
    options.function_tolerance = 1e-15
    options.gradient_tolerance = 1e-15
    options.parameter_tolerance = 1e-14
    options.max_num_iterations = 200

    def refine(q, t, z, X, kept, a):
        q, t = np.array(q, dtype=np.float64), np.array(t, dtype=np.float64)
        problem = pyceres.Problem()
        for i in np.flatnonzero(kept):
            problem.add_residual_block(Reprojection(z[i], X[i]), pyceres.HuberLoss(a), [q, t])
        problem.set_manifold(q, pyceres.QuaternionManifold())
        pyceres.solve(options, problem, pyceres.SolverSummary())
        return q / np.linalg.norm(q) * np.sign(q[0]), t

    return refine


def opencv_refine_lm(points2d, points3d, K, q0, t0, config: RefineConfig):
    import cv2

    q_out, t_out = np.array(q0), np.array(t0)
    for b in range(len(points2d)):
        r = np.linalg.norm(points2d[b] - project_np(q0[b], t0[b], points3d, K), axis=-1)
        inl = r < config.ransac_reproj_px
        if inl.sum() < 4:
            continue
        rvec, _ = cv2.Rodrigues(quat_to_rotmat_np(q0[b]))
        # tvec must be (3, 1): OpenCV 5 misreads a (3,) initial translation.
        tvec = t0[b].reshape(3, 1).copy()
        rvec, tvec = cv2.solvePnPRefineLM(points3d[inl], points2d[b][inl], K, np.zeros(5), rvec, tvec)
        q_out[b], t_out[b] = _rotvec_to_quat_np(rvec.ravel()), tvec.ravel()
    return q_out, t_out


def _rotvec_to_quat_np(w: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(w)
    axis = w / angle if angle > 0 else np.zeros(3)
    q = np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
    return q * np.sign(q[0])


def scipy_huber(points2d, points3d, K, q0, t0, config: RefineConfig):
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    q_out, t_out = np.array(q0), np.array(t0)
    for b in range(len(points2d)):
        ok = np.all(np.isfinite(points2d[b]), -1)

        def residuals(x):
            q = Rotation.from_rotvec(x[:3]).as_quat(scalar_first=True)
            return (project_np(q, x[3:], points3d[ok], K) - points2d[b][ok]).ravel()

        x0 = np.r_[Rotation.from_quat(q0[b], scalar_first=True).as_rotvec(), t0[b]]
        x = least_squares(residuals, x0, loss="huber", f_scale=config.delta_min).x
        q_out[b] = Rotation.from_rotvec(x[:3]).as_quat(scalar_first=True)
        q_out[b] *= np.sign(q_out[b][0])
        t_out[b] = x[3:]
    return q_out, t_out


# --- The benchmark ------------------------------------------------------------------------


def _timed(fn: Callable, repeats: int) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _pose_diff(q_a, t_a, q_b, t_b) -> tuple[np.ndarray, np.ndarray]:
    """Rotation difference (rad) and translation difference relative to |t_b|, per image."""
    dot = np.clip(np.abs(np.sum(q_a * q_b, -1)), 0, 1)
    rot = 2 * np.arctan2(np.sqrt(np.maximum(1 - dot * dot, 0)), dot)
    return rot, np.linalg.norm(t_a - t_b, axis=-1) / np.linalg.norm(t_b, axis=-1)


def run(args) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)

    from jaxpose.metrics import kpec_score
    from jaxpose.pose.ransac import ransac_pnp
    from jaxpose.pose.correspondences import Correspondences
    from jaxpose.pose.salmpe import Schedule, salmpe_jit
    from jaxpose.pose.sharded import pad_batch, place, refine_mesh, sharded_salmpe_jit

    config = RefineConfig(max_lm_steps=args.max_lm_steps)
    fold = make_fold(args.n, seed=args.seed)
    z, X, K, conf = fold["points2d"], fold["points3d"], fold["K"], fold["confidence"]
    n_slow = min(args.n_slow, args.n)

    def score(q, t, n=None):
        n = len(q) if n is None else n
        return float(np.mean(np.asarray(kpec_score(fold["q_gt"][:n], fold["t_gt"][:n], q[:n], t[:n]))))

    rows: list[dict] = []

    def row(method, images, seconds, q, t, **extra):
        rows.append(
            {
                "method": method,
                "images": images,
                "ms_per_image": 1e3 * seconds / images,
                "S": score(q, t, images),
                f"S_first{n_slow}": score(q, t, n_slow),
                **extra,
            }
        )

    t0 = time.perf_counter()
    init = ransac_pnp(z, X, K, None, conf, config)
    row("RANSAC PnP (AP3P, init)", args.n, time.perf_counter() - t0, init.q, init.t)

    camera = Camera.speed()

    corr = Correspondences.create(z, X, camera, init.q, init.t, conf)

    def jax_salmpe(cfg: RefineConfig, n: int):
        a = (corr.take(np.arange(n)), Schedule.from_config(cfg))
        t0 = time.perf_counter()
        compiled = salmpe_jit.lower(*a, config=cfg).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(*a))  # untimed warm-up: the first call also allocates its buffers
        seconds, res = _timed(lambda: jax.block_until_ready(compiled(*a)), args.repeats)
        return compile_s, seconds, jax.tree.map(np.asarray, res)

    compile_s, jax_s, res = jax_salmpe(config, args.n)
    row(
        f"jaxpose SA-LMPE (warm, max_lm_steps={config.max_lm_steps})", args.n, jax_s, res.q, res.t,
        compile_s=compile_s, valid=float(res.valid.mean()), lm_converged=float(res.lm_converged.mean()),
        removed_per_image=float((~res.inliers).sum(1).mean()),
    )
    if args.devices > 1:
        mesh = refine_mesh(args.devices)
        a = place(pad_batch(corr, mesh.size), Schedule.from_config(config), mesh)
        t0 = time.perf_counter()
        compiled = sharded_salmpe_jit(config, mesh).lower(*a).compile()
        c_s = time.perf_counter() - t0
        s, r = _timed(lambda: jax.block_until_ready(compiled(*a)), args.repeats)
        r = jax.tree.map(lambda v: np.asarray(v)[: args.n], r)
        rot, rel_t = _pose_diff(r.q, r.t, res.q, res.t)
        row(
            f"  the same over {args.devices} devices", args.n, s, r.q, r.t, compile_s=c_s,
            max_rot_diff_vs_one_device_rad=float(rot.max()), max_rel_t_diff_vs_one_device=float(rel_t.max()),
            inlier_masks_differ=int(np.any(r.inliers != res.inliers, axis=1).sum()),
        )

    for field, values in (("max_lm_steps", args.steps_sweep), ("polish_steps", args.polish_sweep)):
        sweep = [(v, *jax_salmpe(dataclasses.replace(config, **{field: v}), args.n)) for v in values]
        if not sweep:
            continue
        ref = max(sweep, key=lambda x: x[0])[3]  # the most steps: the others are measured against it
        for value, c_s, s, r in sweep:
            rot, rel_t = _pose_diff(r.q, r.t, ref.q, ref.t)
            row(
                f"  {field}={value}", args.n, s, r.q, r.t, compile_s=c_s,
                valid=float(r.valid.mean()), lm_converged=float(r.lm_converged.mean()),
                max_rot_diff_vs_most_steps_rad=float(rot.max()), max_rel_t_diff_vs_most_steps=float(rel_t.max()),
            )

    ceres_s = None
    if not args.skip_ceres:
        ceres_s, (q_c, t_c, _) = _timed(
            lambda: numpy_salmpe(colmap_refiner(K), z, X, K, init.q, init.t, conf, config), 1
        )
        row("pycolmap refine_absolute_pose SA loop", args.n, ceres_s, q_c, t_c)

    s_cv, (q_cv, t_cv) = _timed(lambda: opencv_refine_lm(z[:n_slow], X, K, init.q[:n_slow], init.t[:n_slow], config), 1)
    row("OpenCV solvePnPRefineLM (init inliers)", n_slow, s_cv, q_cv, t_cv)
    s_sp, (q_sp, t_sp) = _timed(lambda: scipy_huber(z[:n_slow], X, K, init.q[:n_slow], init.t[:n_slow], config), 1)
    row("scipy least_squares huber (one solve)", n_slow, s_sp, q_sp, t_sp)

    if ceres_s is not None:
        for r in rows:
            r["ratio_to_ceres_loop"] = (1e3 * ceres_s / args.n) / r["ms_per_image"]

    check = None
    if not args.skip_ceres and args.check_n > 0:
        n = min(args.check_n, args.n)
        tight = dataclasses.replace(config, max_lm_steps=100)
        _, _, r = jax_salmpe(tight, n)
        s_ref, (q_r, t_r, kept_r) = _timed(
            lambda: numpy_salmpe(ceres_huber_refiner(K), z[:n], X, K, init.q[:n], init.t[:n], conf[:n], config), 1
        )
        rot, rel_t = _pose_diff(r.q, r.t, q_r, t_r)
        check = {
            "images": n,
            "max_rot_diff_rad": float(rot.max()),
            "max_rel_t_diff": float(rel_t.max()),
            "inlier_masks_differ": int(np.any(r.inliers != kept_r, axis=1).sum()),
            "S_jax_unbounded": score(r.q, r.t, n),
            "S_ceres_huber": score(q_r, t_r, n),
            "S_jax_bounded": score(res.q, res.t, n),
            "pyceres_ms_per_image": 1e3 * s_ref / n,
            "pass_1e-6": bool(max(rot.max(), rel_t.max()) < 1e-6),
        }

    _print_table(rows, n_slow, check)
    return {"rows": rows, "check": check, "n": args.n, "repeats": args.repeats, "jax_compile_s": compile_s}


def _print_table(rows: list[dict], n_slow: int, check: dict | None) -> None:
    head = f"{'method':48s} {'images':>6s} {'ms/image':>9s} {'x Ceres':>8s} {'mean S':>9s} {'S first' + str(n_slow):>10s}  notes"
    print(head)
    print("-" * len(head))
    for r in rows:
        ratio = f"{r['ratio_to_ceres_loop']:8.1f}" if "ratio_to_ceres_loop" in r else f"{'-':>8s}"
        notes = ", ".join(
            f"{k}={v:.3g}" for k, v in r.items()
            if k not in ("method", "images", "ms_per_image", "S", f"S_first{n_slow}", "ratio_to_ceres_loop")
        )
        print(
            f"{r['method']:48s} {r['images']:6d} {r['ms_per_image']:9.4f} {ratio} {r['S']:9.6f} "
            f"{r[f'S_first{n_slow}']:10.6f}  {notes}"
        )
    if check is not None:
        print(
            f"\ncorrectness vs pyceres HuberLoss(delta) SA-LMPE on {check['images']} images: "
            f"max rotation diff {check['max_rot_diff_rad']:.2e} rad, max relative translation diff "
            f"{check['max_rel_t_diff']:.2e}, inlier masks differ on {check['inlier_masks_differ']} images -> "
            f"{'PASS' if check['pass_1e-6'] else 'FAIL'} (1e-6); S jax {check['S_jax_unbounded']:.6f} "
            f"vs ceres {check['S_ceres_huber']:.6f} (bounded jax {check['S_jax_bounded']:.6f})"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_refine", description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=2000, help="images in the fold")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5, help="warm runs of jaxpose (the median is reported)")
    parser.add_argument("--max-lm-steps", type=int, default=RefineConfig().max_lm_steps)
    parser.add_argument(
        "--steps-sweep", type=lambda s: [int(x) for x in s.split(",") if x], default=[3, 5, 10, 30],
        help="comma-separated max_lm_steps to compare ('' to skip)",
    )
    parser.add_argument(
        "--polish-sweep", type=lambda s: [int(x) for x in s.split(",") if x], default=[0, 5, 10, 20],
        help="comma-separated polish_steps to compare ('' to skip)",
    )
    parser.add_argument("--n-slow", type=int, default=200, help="images for the slow per-image baselines")
    parser.add_argument("--check-n", type=int, default=200, help="images for the pyceres correctness check")
    parser.add_argument("--skip-ceres", action="store_true", help="skip pycolmap and pyceres (bench extra)")
    parser.add_argument("--devices", type=int, default=1, help="also time SA-LMPE split over this many devices")
    args = parse_args(parser, argv)
    host_device_flag(args.devices)  # before JAX starts its backend
    summary = run(args)
    print(json.dumps(summary))
    return 0 if summary["check"] is None or summary["check"]["pass_1e-6"] else 1


if __name__ == "__main__":
    sys.exit(main())
