"""Refine the poses of a whole fold in one call: RANSAC PnP (unless given) then SA-LMPE.

    python -m experiments.refine --input corr.npz --output poses.npz [--config c.yaml] [--set key=value ...] [--devices N]

Input npz: points2d (B, N, 2) 0-based pixels, points3d (N, 3) metres, K (3, 3), optional
confidence (B, N), optional q_init (B, 4) and t_init (B, 3) (both or neither), optional
depth_range (B, 2): the (min, max) depth t_z in metres each image's box allows
(jaxpose.pose.depth_prior.box_depth_range; rows 0 <= min <= max, no NaN), which bounds
RANSAC's hypotheses and SA-LMPE's poses (a pose beyond it is moved onto the nearer bound
along its ray, valid False), optional image_size (2,): the frame's (width, height) in
pixels, needed by ``pose.box_fallback_iou`` (the invalid poses' translations fitted to the
box of their points2d, grown by the config's ``landmarks.margin``, the ground truth's). Output npz:
q, t, q_init, t_init, inliers, valid (the pose is usable: jaxpose.pose.validity, the
``pose.valid_*`` settings), lm_converged (the final round's LM met its tolerance), pose_std,
box_fitted (the translations the box fallback replaced).
An image whose landmarks are degenerate keeps its initial pose, with valid False. The config file's ``pose:`` section and
``--set pose.key=value`` (or ``--set key=value``) set RefineConfig; its ``landmarks.margin`` is the box
fallback's. The last stdout line is the JSON of the timings in seconds: init_s, compile_s,
refine_s (without compilation).
``--devices N`` splits the batch over N local devices (on a CPU, N host devices are made
unless XLA_FLAGS already sets their count); the poses are the one-device ones.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import jax
import numpy as np

from experiments.cli import parse_args, run_and_report
from jaxpose.config import Config, LandmarksConfig, load_config
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.io import atomic_write
from jaxpose.pose.box_fit import box_fallback
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.ransac import ransac_pnp
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.depth_prior import depth_rows_ok
from jaxpose.pose.salmpe import Schedule, salmpe_jit
from jaxpose.pose.sharded import host_device_flag, pad_batch, place, refine_mesh, sharded_salmpe_jit

REQUIRED = ("points2d", "points3d", "K")
OPTIONAL = ("confidence", "q_init", "t_init", "depth_range", "image_size")


def load_refine_config(path: str | None, overrides: list[str]) -> Config:
    """The config at ``path`` with the ``--set`` overrides applied; a bare ``key=value`` means
    ``pose.key=value``."""
    overrides = [o if "." in o.partition("=")[0] else f"pose.{o}" for o in overrides]
    return load_config(path, overrides)


def _array(data, key: str, ndim: int, last: tuple[int, ...]) -> np.ndarray:
    a = data[key]
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise JaxposeInputError(f"input array {key!r}: expected numbers, got dtype {a.dtype}")
    if a.ndim != ndim or a.shape[ndim - len(last):] != last:
        want = ", ".join(["B", "N"][: ndim - len(last)] + [str(d) for d in last])
        raise JaxposeInputError(f"input array {key!r}: expected shape ({want}), got {a.shape}")
    return a.astype(np.float64)


def load_correspondences(path: str | Path) -> dict:
    """The checked arrays of a correspondence npz, as float64."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise JaxposeInputError(f"{path}: cannot read npz ({e})") from e
    with data:
        missing = [k for k in REQUIRED if k not in data.files]
        if missing:
            raise JaxposeInputError(f"{path}: missing array(s) {missing}; it has {data.files}")
        if ("q_init" in data.files) != ("t_init" in data.files):
            raise JaxposeInputError(f"{path}: give both 'q_init' and 't_init' or neither")
        out = {
            "points2d": _array(data, "points2d", 3, (2,)),
            "points3d": _array(data, "points3d", 2, (3,)),
            "K": _array(data, "K", 2, (3, 3)),
        }
        shapes = {"confidence": (2, ()), "q_init": (2, (4,)), "t_init": (2, (3,)), "depth_range": (2, (2,)),
                  "image_size": (1, (2,))}
        for key, (ndim, last) in shapes.items():
            if key in data.files:
                out[key] = _array(data, key, ndim, last)
    B, N = out["points2d"].shape[:2]
    if out["points3d"].shape[0] != N:
        raise JaxposeInputError(
            f"{path}: 'points3d' has {out['points3d'].shape[0]} landmarks but 'points2d' has N = {N}"
        )
    expect = {"confidence": (B, N), "q_init": (B, 4), "t_init": (B, 3), "depth_range": (B, 2)}
    for key, shape in expect.items():
        if key in out and out[key].shape != shape:
            raise JaxposeInputError(f"{path}: {key!r} must have shape {shape}, got {out[key].shape}")
    if not np.all(np.isfinite(out["K"])):
        raise JaxposeInputError(f"{path}: 'K' is not finite: {out['K'].tolist()}")
    if not np.all(np.isfinite(out["points3d"])):
        raise JaxposeInputError(f"{path}: 'points3d' has non-finite landmarks (they are shared by every image)")
    size = out.get("image_size")
    if size is not None and not (np.all(size >= 1) and np.all(size == np.round(size))):
        raise JaxposeInputError(f"{path}: 'image_size' must be the frame's (width, height) in whole pixels, got {size.tolist()}")
    if "depth_range" in out:
        # Checked here, before RANSAC runs: SA-LMPE takes no NaN row (ransac_pnp would read one
        # as "no prior"), so the file is rejected before anything is computed.
        d = out["depth_range"]
        bad = np.flatnonzero(~depth_rows_ok(d))
        if bad.size:
            raise JaxposeInputError(
                f"{path}: 'depth_range' rows {bad[:5].tolist()} are not 0 <= min <= max (no NaN): {d[bad[:3]].tolist()}"
            )
    return out


def refine_file(input_path: str, output_path: str, config: RefineConfig, devices: int = 1,
                margin: float = LandmarksConfig().margin) -> dict:
    """``margin``: the box fallback's growth of the points2d's box (``landmarks.margin``)."""
    jax.config.update("jax_enable_x64", True)  # before any array; float32 stays available as pose.dtype
    mesh = refine_mesh(devices) if devices > 1 else None
    arrays = load_correspondences(input_path)
    if config.box_fallback_iou and "image_size" not in arrays:
        raise JaxposeInputError(f"{input_path}: pose.box_fallback_iou needs the 'image_size' array (width, height)")
    if "image_size" in arrays:
        size = tuple(int(v) for v in arrays["image_size"])
    else:  # the image size plays no part in the refinement; the principal point's double stands in
        size = (max(1, round(2 * arrays["K"][0, 2])), max(1, round(2 * arrays["K"][1, 2])))
    camera = Camera(K=arrays["K"], dist=np.zeros(5), width=size[0], height=size[1])
    camera.validate(f"{input_path}: 'K'")
    if config.confidence_gate and "confidence" not in arrays:
        raise JaxposeInputError(f"{input_path}: pose.confidence_gate needs the 'confidence' array")

    t0 = time.perf_counter()
    points2d = arrays["points2d"]
    if "q_init" in arrays:
        q_init, t_init = arrays["q_init"], arrays["t_init"]
    else:
        init = ransac_pnp(arrays["points2d"], arrays["points3d"], arrays["K"], None, arrays.get("confidence"), config,
                          depth_range=arrays.get("depth_range"))
        q_init, t_init, points2d = init.q, init.t, init.refinement_points(config)
    init_s = time.perf_counter() - t0

    corr = Correspondences.create(points2d, arrays["points3d"], camera, q_init, t_init, arrays.get("confidence"),
                                  arrays.get("depth_range"))
    args = (corr, Schedule.from_config(config))
    if mesh is None:
        fn = functools.partial(salmpe_jit.lower, config=config)
    else:
        args = place(pad_batch(corr, mesh.size), args[1], mesh)
        fn = sharded_salmpe_jit(config, mesh).lower
    t0 = time.perf_counter()
    compiled = fn(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = jax.block_until_ready(compiled(*args))
    refine_s = time.perf_counter() - t0
    result = jax.tree.map(lambda a: a[: len(q_init)], result)  # without the padding
    q, valid = np.asarray(result.q, np.float64), np.asarray(result.valid, bool)
    t, box_fitted = box_fallback(q, np.asarray(result.t), valid, arrays["points3d"], arrays["points2d"], camera,
                                 margin, config.box_fallback_iou)
    out = {
        "q": q,
        "t": t,
        "q_init": np.asarray(q_init, np.float64),
        "t_init": np.asarray(t_init, np.float64),
        "inliers": np.asarray(result.inliers, bool),
        "valid": valid,
        "lm_converged": np.asarray(result.lm_converged, bool),
        "pose_std": np.asarray(result.pose_std, np.float64),
        "box_fitted": box_fitted,
    }
    atomic_write(output_path, lambda p: np.savez(p, **out))
    print(
        f"refined {len(out['q'])} images: {int(out['valid'].sum())} valid, "
        f"{int(out['lm_converged'].sum())} with a converged final round, "
        f"{float((~out['inliers']).sum(1).mean()):.2f} points removed per image",
        file=sys.stderr,
    )
    return {"init_s": init_s, "compile_s": compile_s, "refine_s": refine_s}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.refine", description=__doc__.split("\n")[0])
    parser.add_argument("--input", required=True, help="correspondence npz")
    parser.add_argument("--output", required=True, help="pose npz to write")
    parser.add_argument("--config", default=None, help="YAML file; its 'pose:' section and landmarks.margin are read")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="pose setting override")
    parser.add_argument("--devices", type=int, default=1, help="local devices to split the batch over")
    args = parse_args(parser, argv)
    host_device_flag(args.devices)

    def job() -> dict:
        cfg = load_refine_config(args.config, args.set)
        return refine_file(args.input, args.output, cfg.pose, args.devices, margin=cfg.landmarks.margin)

    return run_and_report(job)


if __name__ == "__main__":
    sys.exit(main())
