"""Train the landmark HRNet on one fold and score it on the held-out fold.

    python -m experiments.train_landmarks --config configs/quick.yaml --out runs/quick/landmarks
    python -m experiments.train_landmarks ... --boxes runs/quick/detector/heldout_boxes.json

Crops come from the ground-truth boxes (jittered while training); the held-out fold is
scored on ground-truth boxes and, with ``--boxes``, on the detector's. Prints and writes
``eval.json``: median / mean / p90 landmark error in pixels of the (scaled) images.
Several processes (hosts, or one process per GPU): start the same command in each with
``--distributed`` (see README); process 0 writes the results.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.cli import exit_status, parse_args
from jaxpose import distributed
from jaxpose.config import Config, add_config_arguments, config_to_dict, load_config
from jaxpose.data import fold_indices, open_training_split
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write_json
from jaxpose.landmarks import read_landmarks
from jaxpose.train.loop import train
from jaxpose.train.tasks import ground_truth, landmark_errors, landmark_task, predict_all

SECTIONS = ("data", "landmarks", "model", "heatmaps", "train")


# Shared with experiments.train_detector: arguments, config, dataset and folds, the report.
def parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_config_arguments(p)
    p.add_argument("--out", required=True, help="run folder: checkpoints/, metrics.jsonl, eval.json")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--landmarks", default=None, help="3D landmarks JSON (default: the Tango model's 11 points)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    distributed.add_arguments(p)
    return p


def setup(args: argparse.Namespace):
    """(config, dataset, landmark points, ground truth, train indices, held-out indices)."""
    distributed.initialize(args)
    cfg = load_config(args.config, args.overrides)
    root = Path(cfg.data.root)
    if not root.exists():
        raise JaxposeInputError(
            f"{root}: no dataset; generate one with python -m experiments.make_synthetic --out {root}"
        )
    ds = open_training_split(cfg.data)
    points = TANGO_LANDMARKS if args.landmarks is None else read_landmarks(args.landmarks).points
    points = np.asarray(points, np.float64)
    truth = ground_truth(ds, points, cfg.landmarks.margin)
    train_idx, held = fold_indices(len(ds), cfg.train.fold, cfg.data.n_folds)
    return cfg, ds, points, truth, train_idx, held


def run_config(cfg: Config, sections: tuple[str, ...]) -> dict:
    """The sections that determine a run's result (stored with its checkpoints)."""
    full = config_to_dict(cfg)
    return {k: full[k] for k in sections}


def finish(out: Path, report: dict) -> dict:
    if distributed.is_writer():
        atomic_write_json(out / "eval.json", report)
        print(json.dumps(report))
    return report


def read_boxes(path: str | Path, filenames: tuple[str, ...], indices: np.ndarray) -> np.ndarray:
    """Boxes (full dataset rows; only ``indices`` filled) from a {filename: [x0, y0, x1, y1]} file."""
    table = json.loads(Path(path).read_text())
    boxes = np.full((len(filenames), 4), np.nan)
    for i in indices:
        if filenames[i] not in table:
            raise JaxposeInputError(f"{path}: no box for {filenames[i]}")
        boxes[i] = table[filenames[i]]
    return boxes


def main(argv: list[str] | None = None) -> dict:
    p = parser("python -m experiments.train_landmarks", "Train the landmark HRNet on one fold.")
    p.add_argument("--boxes", default=None, help="detector boxes JSON to also score the held-out fold on")
    args = parse_args(p, argv)
    cfg, ds, points, truth, train_idx, held = setup(args)
    out = Path(args.out)
    task = landmark_task(ds, points, cfg, truth)
    t0 = time.perf_counter()
    state = train(
        task, cfg.train, train_idx, out, config=run_config(cfg, SECTIONS), resume=args.resume,
        progress=not args.no_progress,
    )
    report = {"fold": cfg.train.fold, "train_images": len(train_idx), "train_seconds": time.perf_counter() - t0}
    uv, _, _ = predict_all(task, cfg, state.variables, held, cfg.train.batch_size, cfg.train.workers)
    report["gt_boxes"] = landmark_errors(truth, held, uv)
    if args.boxes:
        boxed = landmark_task(ds, points, cfg, truth, boxes=read_boxes(args.boxes, ds.filenames, held))
        uv, _, _ = predict_all(boxed, cfg, state.variables, held, cfg.train.batch_size, cfg.train.workers)
        report["detector_boxes"] = landmark_errors(truth, held, uv)
    return finish(out, report)


if __name__ == "__main__":
    sys.exit(exit_status(main))
