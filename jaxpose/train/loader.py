"""Batches built in worker threads with prefetch (decoding and cv2 warps release the GIL).

Batch ``step`` is a pure function of (seed, step): epoch e = step // steps_per_epoch visits
the indices in the permutation drawn from (seed, e) (with sampling weights: as many indices
drawn with replacement in proportion to them), and each sample's augmentation draws from
(seed, step, index). So a resumed run sees exactly the batches an uninterrupted one
would, and the data position is the step.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import time
from typing import Callable, Iterator

import numpy as np

from jaxpose.errors import JaxposeInputError

log = logging.getLogger(__name__)

# sample(index, rng) -> dict of arrays with a float "valid"; rng None means no augmentation.
SampleFn = Callable[[int, "np.random.Generator | None"], dict]


@dataclasses.dataclass
class Batch:
    step: int
    arrays: dict[str, np.ndarray]
    build_seconds: float  # one worker's wall time for this batch
    skipped: int  # unreadable images in it


def stack_samples(samples: list[dict | None], where: str) -> tuple[dict[str, np.ndarray], int]:
    """Stack; a failed sample (None) becomes zeros with ``valid`` 0, so shapes stay static."""
    good = [s for s in samples if s is not None]
    if not good:
        raise JaxposeInputError(f"{where}: every image of the batch is unreadable")
    blank = {k: np.zeros_like(v) for k, v in good[0].items()}
    filled = [blank if s is None else s for s in samples]
    return {k: np.stack([s[k] for s in filled]) for k in blank}, len(samples) - len(good)


class Loader:
    def __init__(
        self,
        sample: SampleFn,
        indices: np.ndarray,
        batch_size: int,
        seed: int,
        *,
        workers: int = 4,
        prefetch: int = 4,
        rows: slice | None = None,  # this host's rows of each global batch
        weights: np.ndarray | None = None,  # per index of ``indices``: drawn in proportion to them
    ):
        if len(indices) < batch_size:
            raise JaxposeInputError(f"{len(indices)} training images are fewer than train.batch_size {batch_size}")
        self.sample = sample
        self.indices = np.asarray(indices)
        self.batch_size = batch_size
        self.seed = seed
        self.workers = workers
        self.prefetch = max(prefetch, 1)
        self.rows = rows or slice(0, batch_size)
        self.steps_per_epoch = len(self.indices) // batch_size  # the last partial batch is dropped
        self.p = None
        if weights is not None:
            weights = np.asarray(weights, np.float64)
            if weights.shape != self.indices.shape:
                raise JaxposeInputError(f"sampling weights: expected one per training image, shape "
                                        f"{self.indices.shape}; got shape {weights.shape}")
            bad = ~np.isfinite(weights) | (weights < 0)
            if bad.any() or not weights.sum() > 0:
                where = f"image {self.indices[bad][0]} has {weights[bad][0]}" if bad.any() else "all are zero"
                raise JaxposeInputError(f"sampling weights must be finite, non-negative and not all zero: {where}")
            self.p = weights / weights.sum()

    def batch_indices(self, step: int) -> np.ndarray:
        epoch, b = divmod(step, self.steps_per_epoch)
        rng = np.random.default_rng([self.seed, epoch])
        order = rng.permutation(self.indices) if self.p is None else rng.choice(self.indices, len(self.indices), p=self.p)
        return order[b * self.batch_size : (b + 1) * self.batch_size]

    def _load(self, step: int, i: int) -> dict | None:
        try:
            return self.sample(int(i), np.random.default_rng([self.seed, step, int(i)]))
        except JaxposeInputError as e:
            log.warning("step %d: skipping image %d: %s", step, i, e)
            return None

    def build(self, step: int) -> Batch:
        t0 = time.perf_counter()
        idx = self.batch_indices(step)[self.rows]
        arrays, skipped = stack_samples([self._load(step, i) for i in idx], f"step {step}")
        return Batch(step, arrays, time.perf_counter() - t0, skipped)

    def iterate(self, start: int, stop: int) -> Iterator[Batch]:
        """Batches ``start`` .. ``stop - 1`` in order, ``prefetch`` of them being built ahead."""
        with concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="loader") as pool:
            pending: collections.deque = collections.deque()
            next_step = start
            while next_step < stop or pending:
                while next_step < stop and len(pending) < self.prefetch:
                    pending.append(pool.submit(self.build, next_step))
                    next_step += 1
                yield pending.popleft().result()

    def images_per_second(self, batch: Batch) -> float:
        """Loader throughput alone: ``workers`` batches are built at once."""
        return min(self.workers, self.prefetch) * len(next(iter(batch.arrays.values()))) / max(batch.build_seconds, 1e-9)


def evaluation_batches(sample: SampleFn, indices: np.ndarray, batch_size: int, workers: int = 4) -> Iterator[tuple[np.ndarray, dict]]:
    """(indices, arrays) over ``indices`` without augmentation. A short last batch is padded to
    ``batch_size`` rows with copies of its last image (``indices`` holds only the real ones), so
    that every batch has the shape one compilation was made for."""
    chunks = [indices[i : i + batch_size] for i in range(0, len(indices), batch_size)]

    def load(chunk):
        out = []
        for i in chunk:
            try:
                out.append(sample(int(i), None))
            except JaxposeInputError as e:
                log.warning("skipping image %d: %s", i, e)
                out.append(None)
        arrays = stack_samples(out, f"images {chunk[0]}..{chunk[-1]}")[0]
        pad = batch_size - len(chunk)
        return chunk, {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v for k, v in arrays.items()}

    with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="eval-loader") as pool:
        yield from pool.map(load, chunks)
