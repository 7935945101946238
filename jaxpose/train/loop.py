"""The training loop: jit-compiled data-parallel step, checkpoints, metrics, progress.

Randomness: the weights are drawn from ``train.seed``; the loader's crops from
(seed, step, index); the on-device colour jitter from ``fold_in(key(seed), step)``. So a run
is a function of its config, and a resumed one repeats the uninterrupted one exactly.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import time
from pathlib import Path
from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm import tqdm

from jaxpose import compilation
from jaxpose.data.crops import colour_jitter
from jaxpose.distributed import is_writer
from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write
from jaxpose.models import init_variables
from jaxpose.models.hrnet import BN_MOMENTUM
from jaxpose.train.checkpoint import Checkpoints
from jaxpose.train.config import AugmentConfig, TrainConfig
from jaxpose.train.loader import Batch, Loader
from jaxpose.train.sharding import (
    batch_mesh,
    batch_sharding,
    check_batch_size,
    local_slice,
    put_batch,
    put_replicated,
    replicated,
    to_local,
)
from jaxpose.train.state import TrainState, ema_update, lr_schedule, make_optimizer
from jaxpose.train.tasks import Task, to_input

logger = logging.getLogger(__name__)


PRECISE_BN_FILE = "batch_stats_precise.msgpack"  # beside the checkpoints (train.bn_stats_images)


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the checkpoints on disk predate it."""


def make_train_step(task: Task, augment: AugmentConfig, mesh) -> Callable:
    """jit(state, batch, key) -> (state, loss), the batch split over ``mesh``."""
    return _train_step(task.loss, augment, mesh)


@functools.lru_cache(maxsize=16)
def _train_step(loss_of: Callable, augment: AugmentConfig, mesh) -> Callable:
    """Cached on what the step depends on, so runs of one task share a compilation."""

    def step(state: TrainState, batch: dict, key: jax.Array):
        key = jax.random.fold_in(key, state.step)
        images = colour_jitter(key, to_input(batch["image"]), augment.brightness, augment.contrast)

        def loss_fn(params):
            variables = {"params": params, "batch_stats": state.batch_stats}
            out, updates = state.apply_fn(variables, images, train=True, mutable=["batch_stats"])
            return loss_of(out, batch), updates["batch_stats"]

        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        return state.apply_gradients(grads, batch_stats), loss

    repl = replicated(mesh)
    return jax.jit(step, in_shardings=(repl, batch_sharding(mesh), repl), out_shardings=(repl, repl))


@functools.lru_cache(maxsize=16)
def _average_step(decay: float, mesh) -> Callable:
    """jit(average, latest, step) -> the moving average moved toward ``latest`` (train.ema_decay):
    the average alone in and out, not the whole state (which XLA would copy: 25 against 9 ms
    a step for the quick landmark net's 1.46 M parameters)."""
    def update(average, latest, step):
        return ema_update(average, latest, decay, step)

    repl = replicated(mesh)
    return jax.jit(update, in_shardings=repl, out_shardings=repl)


def precise_batch_stats(state: TrainState, batches: Iterable[Batch], augment: AugmentConfig, mesh, key: jax.Array):
    """Each BatchNorm's statistics as the mean over ``batches`` of the batch statistics a
    train-mode pass computes ("precise BN"; the batches' augmentation as in training)."""
    stats_of = _batch_stats(augment, mesh)
    total, n = None, 0
    for batch in batches:
        stats = stats_of(state, put_batch(batch.arrays, mesh), key, batch.step)
        total = stats if total is None else jax.tree.map(jnp.add, total, stats)
        n += 1
    if not n:
        raise ValueError("precise_batch_stats: no batch given")
    return jax.tree.map(lambda s: s / n, total)


@functools.lru_cache(maxsize=16)
def _batch_stats(augment: AugmentConfig, mesh) -> Callable:
    def stats(state: TrainState, batch: dict, key: jax.Array, step: jax.Array):
        key_step = jax.random.fold_in(key, step)
        images = colour_jitter(key_step, to_input(batch["image"]), augment.brightness, augment.contrast)
        # From zero running statistics flax's update, momentum x running + (1 - momentum) x
        # batch, leaves (1 - momentum) x the batch's own statistics.
        zeros = jax.tree.map(jnp.zeros_like, state.batch_stats)
        variables = {"params": state.variables["params"], "batch_stats": zeros}  # the moving average's, if kept
        _, updates = state.apply_fn(variables, images, train=True, mutable=["batch_stats"])
        return jax.tree.map(lambda s: s / (1 - BN_MOMENTUM), updates["batch_stats"])

    repl = replicated(mesh)
    return jax.jit(stats, in_shardings=(repl, batch_sharding(mesh), repl, repl), out_shardings=repl)


def _with_precise_batch_stats(
    state: TrainState, task: Task, cfg: TrainConfig, loader: Loader, total: int, mesh, key: jax.Array, path: Path
) -> TrainState:
    """``state`` with precise BN statistics (``train.bn_stats_images``) from the batches after
    the last step's: read from ``path`` if it holds those of these parameters, else computed
    and written there."""
    n_batches = cfg.bn_stats_images // cfg.batch_size
    local = to_local(state)
    # The parameters' sum tells a retrained net in the same folder from the one the file is of.
    meta = {"step": int(local.step), "batches": n_batches, "batch_size": cfg.batch_size,
            "params_sum": float(sum(np.asarray(x, np.float64).sum() for x in jax.tree.leaves(local.variables["params"])))}
    if path.exists():
        saved = serialization.msgpack_restore(path.read_bytes())
        if saved.get("meta") == meta:
            stats = serialization.from_state_dict(local.batch_stats, saved["batch_stats"])
            return state.with_predicting_batch_stats(put_replicated(stats, mesh))
        logger.info("%s: %s holds BN statistics of other parameters or settings: recomputing them", task.name, path)
    t0 = time.perf_counter()
    stats = precise_batch_stats(state, loader.iterate(total, total + n_batches), cfg.augment, mesh, key)
    logger.info("%s: BN statistics from %d training batches of %d (precise BN), %.1f s",
                task.name, n_batches, cfg.batch_size, time.perf_counter() - t0)
    if is_writer():
        tree = {"meta": meta, "batch_stats": serialization.to_state_dict(to_local(stats))}
        blob = serialization.msgpack_serialize(tree)
        atomic_write(path, lambda p: p.write_bytes(blob))
    return state.with_predicting_batch_stats(stats)


def initial_state(task: Task, cfg: TrainConfig, steps_per_epoch: int) -> TrainState:
    variables = init_variables(task.model, (1, task.window[1], task.window[0], 1), cfg.seed, task.init)
    return TrainState.create(task.model.apply, variables, make_optimizer(cfg, steps_per_epoch), cfg.ema_decay)


def train(
    task: Task,
    cfg: TrainConfig,
    train_indices: np.ndarray,
    out_dir: str | Path,
    *,
    config: dict,
    resume: bool = False,
    progress: bool = True,
    devices=None,
    on_step: Callable[[int], None] | None = None,
) -> TrainState:
    """Train ``task`` for ``cfg.epochs``; ``config`` (plain dict) is stored with each checkpoint.

    Checkpoints go to ``out_dir/checkpoints``, metrics to ``out_dir/metrics.jsonl``.
    ``on_step(step)`` runs after each step (and its checkpoint). In a multi-process run every
    process calls this with the same arguments (``out_dir`` on a shared file system); process 0
    writes the metrics and shows the progress bar, the others log each metrics record. The
    state returned is this process's copy.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = batch_mesh(devices)
    check_batch_size(cfg.batch_size, mesh)
    loader = Loader(
        task.sample, train_indices, cfg.batch_size, cfg.seed,
        workers=cfg.workers, prefetch=cfg.prefetch, rows=local_slice(cfg.batch_size),
        weights=None if task.weights is None else task.weights[train_indices],
    )
    spe = loader.steps_per_epoch
    total = cfg.epochs * spe
    schedule = lr_schedule(cfg, spe)
    state = put_replicated(initial_state(task, cfg, spe), mesh)
    ckpt = Checkpoints(out_dir / "checkpoints", cfg.checkpoint_every, cfg.keep_checkpoints)
    try:
        if ckpt.latest_step() is not None:
            if not resume:
                raise JaxposeInputError(
                    f"{ckpt.directory} already holds checkpoints (step {ckpt.latest_step()}); "
                    "pass --resume to continue that run, or choose another output folder"
                )
            tree, _ = ckpt.restore(state.checkpoint_tree(), config)
            state = state.with_checkpoint_tree(put_replicated(tree, mesh))
        step_fn = make_train_step(task, cfg.augment, mesh)
        average_fn = _average_step(cfg.ema_decay, mesh) if state.ema is not None else None
        key = put_replicated(jax.random.key(cfg.seed), mesh)
        start = int(state.step)
        metrics = _MetricsLog(out_dir / "metrics.jsonl", task.name, start)
        compiles = compilation.count_compilations()
        bar = tqdm(total=total, initial=start, desc=task.name, disable=not (progress and is_writer()), unit="step")
        for batch in loader.iterate(start, total):
            t0, compiled_before = time.perf_counter(), compiles.in_this_thread()
            # The step never sees the moving average: one program with or without it.
            new_state, loss = step_fn(state.replace(ema=None), put_batch(batch.arrays, mesh), key)
            loss = float(loss)  # waits for the step: the time is the step's alone
            step_seconds = time.perf_counter() - t0
            if average_fn is not None:  # ~9 ms a step for the quick landmark net, not in step_seconds
                latest = {"params": new_state.params, "batch_stats": new_state.batch_stats}
                new_state = new_state.replace(ema=average_fn(state.ema, latest, new_state.step))
            if batch.step > start and compiles.in_this_thread() > compiled_before:
                # Only the first step should compile; a later one means shapes or dtypes changed.
                logger.warning("%s: the train step recompiled at step %d (%.1f s)", task.name, batch.step + 1, step_seconds)
            elif batch.step == start:
                logger.info("%s: first train step %.1f s (%s)", task.name, step_seconds, compiles.summary())
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"{task.name}: the loss is {loss} at step {batch.step + 1}; training stopped. "
                    f"The last good checkpoint is step {ckpt.latest_step()} in {ckpt.directory}"
                )
            state, step = new_state, batch.step + 1
            ckpt.save(step, state.checkpoint_tree(), _meta(config, step, spe), force=step == total)
            record = metrics.add(
                step=step, loss=loss, skipped=batch.skipped,
                step_images_per_s=cfg.batch_size / step_seconds,
                loader_images_per_s=loader.images_per_second(batch),
            )
            if step % cfg.log_every == 0 or step == total:
                line = metrics.write(epoch=step / spe, lr=float(schedule(step)))
                if not is_writer():
                    logger.info("%s: step %d/%d, loss %.4g", task.name, step, total, line["loss"])
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3g}", img_s=f"{record['step_images_per_s']:.1f}")
            if on_step is not None:
                on_step(step)
        bar.close()
        if cfg.bn_stats_images:
            state = _with_precise_batch_stats(state, task, cfg, loader, total, mesh, key, out_dir / PRECISE_BN_FILE)
        return to_local(state)
    finally:
        ckpt.close()


def _records(path: Path) -> list[tuple[int, str]]:
    """(step, line) of each line of a metrics log; a half-written last line (a kill during its
    append) is dropped, any other unreadable line is an error naming the file and line."""
    lines = path.read_text().splitlines()
    records = []
    for i, line in enumerate(lines):
        try:
            records.append((int(json.loads(line)["step"]), line))
        except (ValueError, KeyError, TypeError):
            if i < len(lines) - 1:
                raise JaxposeInputError(f"{path}: line {i + 1} is not a metrics record: {line[:80]!r}") from None
    return records


def _meta(config: dict, step: int, steps_per_epoch: int) -> dict:
    epoch, batch = divmod(step, steps_per_epoch)
    return {"config": config, "data_position": {"step": step, "epoch": epoch, "batch_in_epoch": batch}}


class _MetricsLog:
    """Averages since the last record; one JSON line per record, appended. A resumed run
    continues the file from its checkpoint's step: the records a killed run wrote after that
    step (steps it repeats now) are dropped first, so that every step has one record."""

    def __init__(self, path: Path, task: str, start: int):
        self.path, self.task = path, task
        if is_writer() and path.exists():
            kept = [line for step, line in _records(path) if step <= start]
            atomic_write(path, lambda p: p.write_text("".join(line + "\n" for line in kept)))
        self.t0 = time.perf_counter()
        self.pending: list[dict] = []

    def add(self, **values) -> dict:
        self.pending.append(values)
        return values

    def write(self, **extra) -> dict:
        """Append the record (process 0 only) and return it."""
        last = self.pending[-1]
        record = {
            "task": self.task,
            "step": last["step"],
            "loss": float(np.mean([p["loss"] for p in self.pending])),
            "step_images_per_s": float(np.median([p["step_images_per_s"] for p in self.pending])),
            "loader_images_per_s": float(np.median([p["loader_images_per_s"] for p in self.pending])),
            "skipped_images": int(sum(p["skipped"] for p in self.pending)),
            "elapsed_s": time.perf_counter() - self.t0,
            **extra,
        }
        if is_writer():
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")
        self.pending = []
        return record
