"""Train the single-object detector on one fold; score IoU on the held-out fold.

    python -m experiments.train_detector --config configs/quick.yaml --out runs/quick/detector

Writes ``eval.json`` (mean / median IoU against the relaxed ground-truth boxes) and
``heldout_boxes.json`` ({filename: [x0, y0, x1, y1]}) for ``train_landmarks --boxes``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from experiments.cli import exit_status, parse_args
from experiments.train_landmarks import finish, parser, run_config, setup
from jaxpose import distributed
from jaxpose.io import atomic_write_json
from jaxpose.metrics.boxes import iou_report
from jaxpose.train.loop import train
from jaxpose.train.tasks import detector_task, predict_all

SECTIONS = ("data", "landmarks", "detector")


def main(argv: list[str] | None = None) -> dict:
    p = parser("python -m experiments.train_detector", "Train the single-object detector on one fold.")
    args = parse_args(p, argv)
    cfg, ds, _, truth, train_idx, held = setup(args)
    out = Path(args.out)
    task = detector_task(ds, cfg, truth)
    t0 = time.perf_counter()
    run = cfg.detector.train
    state = train(
        task, run, train_idx, out, config=run_config(cfg, SECTIONS), resume=args.resume, progress=not args.no_progress
    )
    report = {"fold": run.fold, "train_images": len(train_idx), "train_seconds": time.perf_counter() - t0}
    boxes, _, _ = predict_all(task, cfg, state.variables, held, run.batch_size, run.workers)
    if distributed.is_writer():
        boxes_json = {ds.filenames[i]: [float(v) for v in b] for i, b in zip(held, boxes)}
        atomic_write_json(out / "heldout_boxes.json", boxes_json)
    report["boxes"] = {**iou_report(truth.boxes[held], boxes), "n": len(held)}
    return finish(out, report)


if __name__ == "__main__":
    sys.exit(exit_status(main))
