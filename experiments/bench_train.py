"""Throughput benchmark (not a test): HRNet-W32 forward and forward+backward images/s at
256x256 on this machine, GFLOPs per image from XLA's cost analysis, parameter counts.

    python -m experiments.bench_train [--batch 4] [--iters 5]
    python -m experiments.bench_train --params-only --config configs/quick.yaml   # {"params": N}
    python -m experiments.bench_train --train-step --config configs/quick.yaml [--set model.stem_channels=64]

``--train-step`` times the config's own jitted train steps (landmark net and detector, at
their ``batch_size``, on random batches): the median images/s of ``--repeats`` timed runs of
``--iters`` steps each, after an untimed warm-up run (compiling, and the first run after).

The official W32 is 7.1 GMACs (14.2 GFLOPs) at 256x192 with 17 joints; that case is
reported too, to check the topology against it.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse_args
from jaxpose.config import add_config_arguments, load_config
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.models import DETECTOR_OUTPUTS, HRNet, build_hrnet, init_variables
from jaxpose.train.loop import initial_state, make_train_step
from jaxpose.train.sharding import batch_mesh, put_batch
from jaxpose.train.tasks import detector_training, landmark_training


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


def train_step_images_per_s(task, train_cfg, iters: int, repeats: int) -> dict:
    """Median images/s of the task's train step over ``repeats`` runs of ``iters`` steps."""
    mesh = batch_mesh()
    n, side = train_cfg.batch_size, task.input_size
    rng = np.random.default_rng(0)
    k = len(TANGO_LANDMARKS)  # the landmark net's maps; the detector's boxes come from them too
    batch = put_batch(
        {
            "image": rng.integers(0, 256, (n, side, side), dtype=np.uint8),
            "uv": rng.uniform(0.2 * side, 0.8 * side, (n, k, 2)).astype(np.float32),
            "weight": np.ones((n, k), np.float32),
            "valid": np.ones(n, np.float32),
        },
        mesh,
    )
    state = initial_state(task, train_cfg, steps_per_epoch=100)
    step = make_train_step(task, train_cfg.augment, mesh)
    key = jax.random.key(0)
    for _ in range(iters):  # compile, then one untimed run: the first after compiling is slow
        state, loss = step(state, batch, key)
    jax.block_until_ready(loss)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            state, loss = step(state, batch, key)
        jax.block_until_ready(loss)
        runs.append(n * iters / (time.perf_counter() - t0))
    return {"images_per_s": float(np.median(runs)), "runs": [round(r, 2) for r in runs], "batch": n, "input": side}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    p.add_argument("--params-only", action="store_true", help='print {"params": N} of the config\'s landmark model')
    p.add_argument("--train-step", action="store_true", help="time the config's landmark and detector train steps")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per train step (--train-step)")
    args = parse_args(p, argv)
    cfg = load_config(args.config, args.overrides)
    side = cfg.heatmaps.input_size

    def landmark_params() -> int:
        return n_params(build_hrnet(cfg.model, len(TANGO_LANDMARKS)), (1, side, side, 1))

    if args.params_only:
        report = {"params": landmark_params()}
    elif args.train_step:
        report = {
            "devices": [str(d) for d in jax.devices()],
            "landmark_net": train_step_images_per_s(
                landmark_training(cfg, len(TANGO_LANDMARKS)), cfg.train, args.iters, args.repeats
            ),
            "detector": train_step_images_per_s(detector_training(cfg), cfg.detector.train, args.iters, args.repeats),
        }
    else:
        det = cfg.detector
        report = {
            "params": {
                "landmark_model": landmark_params(),
                "detector": n_params(build_hrnet(det.model, DETECTOR_OUTPUTS), (1, det.input_size, det.input_size, 1)),
                "hrnet_w32_17_joints_official": n_params(HRNet(n_out=17, width=32, head="quarter"), (1, 256, 192, 3)),
                "hrnet_w48_17_joints_official": n_params(HRNet(n_out=17, width=48, head="quarter"), (1, 256, 192, 3)),
            },
            **bench_w32(args.batch, args.iters),
        }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
