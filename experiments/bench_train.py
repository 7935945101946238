"""Throughput benchmark (not a test): HRNet-W32 forward and forward+backward images/s at
256x256 on this machine, GFLOPs per image from XLA's cost analysis, parameter counts.

    python -m experiments.bench_train [--batch 4] [--iters 5]
    python -m experiments.bench_train --params-only --config configs/quick.yaml   # {"params": N}
    python -m experiments.bench_train --train-step --config configs/quick.yaml [--set model.stem_channels=64]

``--against-torch`` (PyTorch from the ``torch`` extra) times the same train steps in flax and
in a PyTorch twin (``experiments.torch_hrnet``, parameter counts checked equal), float32 and
bf16 (``model.dtype: bfloat16`` against autocast), interleaved in one run: HRNet-W32 at
256x256 batch 8 (``w32``) and the config's ``landmark_net`` and ``detector``. Last stdout line:
``flax_fp32_img_s``, ``torch_fp32_img_s``, ``flax_bf16_img_s``, ``torch_bf16_img_s``, their
``ratio_*`` and ``compile_s`` (W32 float32, with the compilation cache as configured: pass
``--no-compile-cache`` for a cold compile) for W32, the same per net under ``config``.

    python -m experiments.bench_train --against-torch --config configs/quick.yaml [--cases w32,detector] [--precisions fp32] [--compile-only]

``--train-step`` times the config's own jitted train steps (landmark net and detector, at
their ``batch_size``, on random batches): the median images/s of ``--repeats`` timed runs of
``--iters`` steps each, after an untimed warm-up run (compiling, and the first run after);
``--conv-paths xla,cpu`` times each ``model.conv_path`` interleaved, with ratios to the first.

The official W32 is 7.1 GMACs (14.2 GFLOPs) at 256x192 with 17 joints; that case is
reported too, to check the topology against it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments.cli import exit_status, parse_args
from jaxpose.config import Config, add_config_arguments, load_config
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.models.conv import CONV_PATHS
from jaxpose.models import DETECTOR_OUTPUTS, HRNet, build_hrnet, init_variables
from jaxpose.train.loop import initial_state, make_train_step
from jaxpose.train.sharding import batch_mesh, put_batch
from jaxpose.train.config import HeatmapConfig, ModelConfig
from jaxpose.train.tasks import detector_training, landmark_training


CASES = ("w32", "landmark_net", "detector")


def n_params(model, input_shape) -> int:
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros(input_shape, jnp.float32))
    return sum(math.prod(x.shape) for x in jax.tree.leaves(shapes["params"]))


def gflops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"]) / 1e9


def images_per_second(fn, args, batch: int, iters: int) -> float:
    jax.block_until_ready(fn(*args))  # compile and warm up
    t0 = time.perf_counter()
    for _ in range(iters):
        jax.block_until_ready(fn(*args))
    return batch * iters / (time.perf_counter() - t0)


def bench_w32(batch: int, iters: int) -> dict:
    model = HRNet(n_out=len(TANGO_LANDMARKS), width=32, head="quarter")
    x = jnp.zeros((batch, 256, 256, 1), jnp.float32)
    variables = init_variables(model, x.shape, seed=0)

    def forward(v, x):
        return model.apply(v, x, train=False)

    def loss(params, v, x):
        y, _ = model.apply({**v, "params": params}, x, train=True, mutable=["batch_stats"])
        return jnp.mean(y**2)

    grad = jax.grad(loss)
    official = HRNet(n_out=17, width=32, head="quarter")
    x_official = jnp.zeros((1, 256, 192, 3), jnp.float32)
    v_official = jax.eval_shape(official.init, jax.random.key(0), x_official)
    return {
        "model": "hrnet_w32, 11 landmarks, 1/4-resolution head, float32",
        "devices": [str(d) for d in jax.devices()],
        "batch": batch,
        "forward_images_per_s_256": images_per_second(jax.jit(forward), (variables, x), batch, iters),
        "forward_backward_images_per_s_256": images_per_second(
            jax.jit(grad), (variables["params"], variables, x), batch, iters
        ),
        "gflops_per_image_256x256": gflops(forward, variables, x) / batch,
        "gflops_per_image_256x192_official_w32_17_joints": gflops(
            lambda v, x: official.apply(v, x, train=False), v_official, x_official
        ),
    }


def random_batch(n: int, window: tuple[int, int]) -> dict[str, np.ndarray]:
    """A fixed random batch (uint8 crops, landmarks inside the window); the detector's boxes
    come from the landmarks too."""
    rng = np.random.default_rng(0)
    k = len(TANGO_LANDMARKS)
    return {
        "image": rng.integers(0, 256, (n, window[1], window[0]), dtype=np.uint8),
        "uv": (rng.uniform(0.2, 0.8, (n, k, 2)) * window).astype(np.float32),
        "weight": np.ones((n, k), np.float32),
        "valid": np.ones(n, np.float32),
    }


def flax_runner(task, train_cfg, batch: dict[str, np.ndarray]) -> tuple[Callable[[int], float], float]:
    """(run(iters) -> seconds of that many train steps, seconds to trace and compile the step)."""
    mesh = batch_mesh()
    batch = put_batch(batch, mesh)
    state = initial_state(task, train_cfg, steps_per_epoch=100)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    step = make_train_step(task, train_cfg.augment, mesh).lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t0
    holder = [state]

    def run(iters: int) -> float:
        t0 = time.perf_counter()
        for _ in range(iters):
            holder[0], loss = step(holder[0], batch, key)
        jax.block_until_ready(loss)
        return time.perf_counter() - t0

    run(1)  # the first run after compiling is slow
    return run, compile_s


def median_images_per_s(runners: dict[str, Callable[[int], float]], n: int, iters: int, repeats: int) -> dict:
    """Timed runs interleaved (one of each runner per repeat, so load on the machine hits all
    alike): median images/s and the runs of each."""
    runs: dict[str, list[float]] = {name: [] for name in runners}
    for _ in tqdm(range(repeats), desc="timed runs", leave=False, disable=repeats < 2):
        for name, run in runners.items():
            runs[name].append(n * iters / run(iters))
    return {name: {"images_per_s": float(np.median(r)), "runs": [round(x, 3) for x in r]} for name, r in runs.items()}


def with_conv_path(cfg: Config, path: str) -> Config:
    """``cfg`` with both nets on ``model.conv_path`` ``path``."""
    det = dataclasses.replace(cfg.detector, model=dataclasses.replace(cfg.detector.model, conv_path=path))
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, conv_path=path), detector=det)


def train_steps_images_per_s(cfg: Config, conv_paths: list[str], iters: int, repeats: int) -> dict:
    """Per net of the config: median images/s of its train step over ``repeats`` runs of
    ``iters`` steps, for each of ``conv_paths`` (interleaved), their compile seconds and the
    ratio of each path to the first."""
    report = {}
    for net in ("landmark_net", "detector"):
        runners, entry = {}, {}
        for path in conv_paths:
            c = with_conv_path(cfg, path)
            task, train_cfg = (
                (landmark_training(c, len(TANGO_LANDMARKS)), c.train) if net == "landmark_net" else (detector_training(c), c.detector.train)
            )
            n, side = train_cfg.batch_size, task.window
            runners[path], compile_s = flax_runner(task, train_cfg, random_batch(n, side))
            entry[f"compile_{path}_s"] = round(compile_s, 2)
        timed = median_images_per_s(runners, n, iters, repeats)
        for path, t in timed.items():
            entry[path] = t
            entry[f"ratio_{path}"] = t["images_per_s"] / timed[conv_paths[0]]["images_per_s"]
        report[net] = {**entry, "batch": n, "input": list(side)}
    return report


def w32_config(cfg: Config) -> Config:
    """The issue's reference case: HRNet-W32 (official topology, 1/4-resolution head), 11
    landmarks, 256x256, batch 8, eq. (2)'s MSE, Adam; with the config's ``model.block_outputs``
    (same maths; ``--set model.block_outputs=fused`` times XLA's own fusion)."""
    return dataclasses.replace(
        cfg,
        model=ModelConfig(head="quarter", init="official", block_outputs=cfg.model.block_outputs),
        heatmaps=HeatmapConfig(input_size=256, loss="mse", sigma=2.0),
        train=dataclasses.replace(cfg.train, batch_size=8),
    )


def _with_dtype(model: ModelConfig, dtype: str) -> ModelConfig:
    return dataclasses.replace(model, dtype=dtype)


PRECISIONS = ("fp32", "bf16")


def against_torch(
    cfg: Config, cases: list[str], iters: int, repeats: int, threads: int, compile_only: bool = False,
    precisions: tuple[str, ...] = PRECISIONS,
) -> dict:
    """Flax and the PyTorch twin at each of ``precisions`` (float32, bf16), timed in one run
    (interleaved); with ``compile_only`` just flax's compile times (to check a warm
    compilation cache)."""
    try:
        import torch

        from experiments import torch_hrnet
    except ImportError as e:
        raise JaxposeInputError(f'--against-torch needs PyTorch ({e}); install it with pip install -e ".[torch]"') from None
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    report: dict = {
        "devices": [str(d) for d in jax.devices()], "jax": jax.__version__, "torch": torch.__version__,
        "torch_threads": threads, "iters": iters, "repeats": repeats, "config": {},
    }

    def landmark_case(c: Config, bf16: bool):
        c = dataclasses.replace(c, model=_with_dtype(c.model, "bfloat16" if bf16 else "float32"))
        hm = c.heatmaps
        if hm.coord_weight:
            raise JaxposeInputError("--against-torch: the twin has no heatmaps.coord_weight term; set it to 0")
        loss = lambda out, b: torch_hrnet.landmark_loss(out, b, hm.input_size, hm.loss, hm.sigma)  # noqa: E731
        return landmark_training(c, len(TANGO_LANDMARKS)), c.train, c.model, len(TANGO_LANDMARKS), loss

    def detector_case(c: Config, bf16: bool):
        det = c.detector
        det = dataclasses.replace(det, model=_with_dtype(det.model, "bfloat16" if bf16 else "float32"))
        c = dataclasses.replace(c, detector=det)
        margin = c.landmarks.margin

        def loss(out, b):
            return torch_hrnet.detector_loss(out, b, det.window, det.sigma, det.size_weight, margin, det.loss)

        return detector_training(c), det.train, det.model, DETECTOR_OUTPUTS, loss

    builders = {"w32": (landmark_case, w32_config(cfg)), "landmark_net": (landmark_case, cfg), "detector": (detector_case, cfg)}
    for case in cases:
        build, case_cfg = builders[case]
        runners, entry = {}, {}
        for precision in precisions:
            bf16 = precision == "bf16"
            task, train_cfg, model_cfg, n_out, loss = build(case_cfg, bf16)
            n, side = train_cfg.batch_size, task.window
            batch = random_batch(n, side)
            run, compile_s = flax_runner(task, train_cfg, batch)
            entry.update({f"compile_{precision}_s": round(compile_s, 2), "batch": n, "input": list(side)})
            if compile_only:
                continue
            net = torch_hrnet.HRNet(dataclasses.replace(model_cfg, dtype="float32"), n_out)
            flax_n = n_params(task.model, (1, side[1], side[0], 1))
            if torch_hrnet.n_params(net) != flax_n:
                raise RuntimeError(f"{case}: the PyTorch twin has {torch_hrnet.n_params(net)} parameters, flax {flax_n}")
            aug = train_cfg.augment
            torch_step = torch_hrnet.make_train_step(net, loss, train_cfg.lr, aug.brightness, aug.contrast, bf16)
            torch_batch = {k: torch.from_numpy(v) for k, v in batch.items()}

            def torch_run(iters: int, step=torch_step, b=torch_batch) -> float:
                t0 = time.perf_counter()
                for _ in range(iters):
                    step(b)
                return time.perf_counter() - t0

            torch_run(2)  # warm-up (allocator, oneDNN primitives)
            runners[f"flax_{precision}"], runners[f"torch_{precision}"] = run, torch_run
            entry["params"] = flax_n
        for name, t in median_images_per_s(runners, n, iters, repeats).items():
            entry[f"{name}_img_s"] = t["images_per_s"]
            entry[f"{name}_runs"] = t["runs"]
        for precision in precisions if runners else ():
            entry[f"ratio_{precision}"] = entry[f"flax_{precision}_img_s"] / entry[f"torch_{precision}_img_s"]
        print(f"{case}: {json.dumps(entry)}", file=sys.stderr, flush=True)
        if case == "w32":
            report.update({k: v for k, v in entry.items()})
            if "compile_fp32_s" in entry:
                report["compile_s"] = entry["compile_fp32_s"]
        else:
            report["config"][case] = entry
    return report


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    p.add_argument("--params-only", action="store_true", help='print {"params": N} of the config\'s landmark model')
    p.add_argument("--train-step", action="store_true", help="time the config's landmark and detector train steps")
    p.add_argument(
        "--against-torch", action="store_true",
        help="time the train steps against a PyTorch twin (torch extra): W32 256^2 batch 8, and the config's nets",
    )
    p.add_argument(
        "--cases", default=",".join(CASES), help=f"comma-separated cases of --against-torch, of {','.join(CASES)}"
    )
    p.add_argument(
        "--conv-paths", default=None,
        help="--train-step: comma-separated model.conv_path values, timed interleaved (default: the config's)",
    )
    p.add_argument("--compile-only", action="store_true", help="--against-torch: only flax's compile times")
    p.add_argument(
        "--precisions", default=",".join(PRECISIONS),
        help="--against-torch: comma-separated, of fp32 (float32) and bf16 (model.dtype bfloat16 against autocast)",
    )
    p.add_argument("--torch-threads", type=int, default=2, help="torch.set_num_threads for --against-torch")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per train step (--train-step)")
    args = parse_args(p, argv)
    cfg = load_config(args.config, args.overrides)
    side = cfg.heatmaps.input_size

    def landmark_params() -> int:
        return n_params(build_hrnet(cfg.model, len(TANGO_LANDMARKS)), (1, side, side, 1))

    if args.against_torch:
        cases = [c for c in args.cases.split(",") if c]
        unknown = sorted(set(cases) - set(CASES))
        if unknown or not cases:
            raise JaxposeInputError(f"--cases {args.cases!r}: expected some of {list(CASES)}")
        precisions = tuple(x for x in args.precisions.split(",") if x)
        if not precisions or set(precisions) - set(PRECISIONS) or len(set(precisions)) < len(precisions):
            raise JaxposeInputError(f"--precisions {args.precisions!r}: expected some of {list(PRECISIONS)}, once each")
        report = against_torch(cfg, cases, args.iters, args.repeats, args.torch_threads, args.compile_only, precisions)
    elif args.params_only:
        report = {"params": landmark_params()}
    elif args.train_step:
        paths = [c for c in (args.conv_paths or cfg.model.conv_path).split(",") if c]
        if not paths or set(paths) - set(CONV_PATHS):
            raise JaxposeInputError(f"--conv-paths {args.conv_paths!r}: expected some of {list(CONV_PATHS)}")
        report = {"devices": [str(d) for d in jax.devices()], **train_steps_images_per_s(cfg, paths, args.iters, args.repeats)}
    else:
        det = cfg.detector
        report = {
            "params": {
                "landmark_model": landmark_params(),
                "detector": n_params(build_hrnet(det.model, DETECTOR_OUTPUTS), (1, det.window[1], det.window[0], 1)),
                "hrnet_w32_17_joints_official": n_params(HRNet(n_out=17, width=32, head="quarter"), (1, 256, 192, 3)),
                "hrnet_w48_17_joints_official": n_params(HRNet(n_out=17, width=48, head="quarter"), (1, 256, 192, 3)),
            },
            **bench_w32(args.batch, args.iters),
        }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    sys.exit(exit_status(main))
