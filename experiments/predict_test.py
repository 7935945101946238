"""Predict the test set with the fold models of a cross-validation run; write the submission.

    python -m experiments.predict_test --run runs/quick [--out runs/quick/submission.csv]

The fold models' outputs are averaged (paper §4.2: the six landmark nets' heatmaps, and
likewise the detectors' maps) in one jitted call, then decoded, initialised with RANSAC PnP
and refined with SA-LMPE. Rows: ``test`` then ``real_test`` (SPEED), or ``lightbox`` then
``sunlamp`` (SPEED+), each split only if present. When the synthetic set's held-out labels
(``test_labels.json``) exist, the submission is scored with experiments.score.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import jax
import numpy as np

from experiments import cv_fold
from experiments.cli import parse_args, run_and_report
from experiments.score import score
from jaxpose.config import Config, build_config
from jaxpose.data import detect_layout, fold_indices, open_split, train_split
from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write_json
from jaxpose.landmarks import read_landmarks
from jaxpose.metrics import write_submission
from jaxpose.train.ensemble import stack_variables
from jaxpose.train.tasks import Truth, choose_boxes, detector_boxes, predict_landmarks, predict_voters

TEST_SPLITS = {"speed": ("test", "real_test"), "speedplus": ("lightbox", "sunlamp")}
HELD_OUT_LABELS = "test_labels.json"

log = logging.getLogger("predict_test")


def fold_dirs(run: Path) -> list[Path]:
    """The folds of a ``--fold all`` run, or the single fold of a one-fold run."""
    dirs = sorted(p for p in run.glob("fold*") if (p / "stages.json").exists())
    dirs = dirs or ([run] if (run / "stages.json").exists() else [])
    unfinished = [d for d in dirs if "landmark_net" not in json.loads((d / "stages.json").read_text())]
    if not dirs or unfinished:
        raise JaxposeInputError(
            f"{run}: no finished cv_fold run here"
            + (f" ({unfinished[0]} has not trained its landmark net)" if unfinished else "")
        )
    return dirs


def fold_config(fold_dir: Path) -> Config:
    return build_config(Config, json.loads((fold_dir / "config.json").read_text()), str(fold_dir / "config.json"))


def trained_nets(cfg: Config, fold_dir: Path, train_ds, points: np.ndarray) -> tuple[cv_fold.Trained, cv_fold.Trained]:
    """The fold's detector and landmark net (each one net or an ensemble's members), restored
    from their final checkpoints."""
    train_idx, _ = fold_indices(len(train_ds), cfg.train.fold, cfg.data.n_folds)
    truth = cv_fold.load_truth(fold_dir)
    return (cv_fold.train_detector(cfg, train_ds, truth, train_idx, fold_dir, progress=False),
            cv_fold.train_landmark_net(cfg, train_ds, points, truth, train_idx, fold_dir, progress=False))


def no_labels(n: int, k: int, camera) -> Truth:
    """Test images have no ground truth; the crop samplers only need arrays of the shapes."""
    full = np.array([-0.5, -0.5, camera.width - 0.5, camera.height - 0.5])
    return Truth(uv=np.zeros((n, k, 2)), visible=np.zeros((n, k), bool), boxes=np.tile(full, (n, 1)))


def predict_split(cfg: Config, ds, points, det_vars, lm_vars, progress: bool = True) -> dict:
    idx = np.arange(len(ds))
    blank = no_labels(len(ds), len(points), ds.camera)
    several = cfg.detector.n_boxes > 1
    boxes, box_conf, box_ok = detector_boxes(ds, cfg, blank, det_vars, idx, True, candidates=several,
                                             progress=progress)
    if several:  # as in the cv_fold run: the landmark net checks the detector's peaks
        boxes = choose_boxes(ds, points, cfg, blank, lm_vars, idx, boxes, ensemble=True, progress=progress,
                             candidate_confidence=box_conf)[0]
    boxed = dataclasses.replace(blank, boxes=boxes)
    uv, conf, ok = predict_landmarks(ds, points, cfg, boxed, lm_vars, idx, boxes, True,
                                     candidates=cfg.heatmaps.points_per_landmark > 1, progress=progress)
    # As in the cv_fold run: RANSAC on the candidates within the boxes' depth range, then
    # SA-LMPE on the points RANSAC chose, within the same range, and the box fallback.
    init, chosen_conf, depth = cv_fold.initial_poses(cfg, ds.camera, points, uv, conf, boxes)
    out = cv_fold.refined_poses(cfg, ds.camera, points, init, chosen_conf, depth, uv[:, :, 0] if uv.ndim == 4 else uv)
    if cfg.heatmaps.view_voters:  # and the view voters' attitude vote
        voter_uv, voter_conf, voters_ok = predict_voters(ds, points, cfg, boxed, lm_vars, idx, boxes, True,
                                                         progress=progress)
        out = cv_fold.voted_poses(cfg, ds.camera, points, out, voter_uv, voter_conf, boxes)
        ok &= voters_ok
    return {"q": out["q"], "t": out["t"], "readable": ok & box_ok, "valid": out["valid"]}


def run(run_dir: Path, out: Path, progress: bool = True) -> dict:
    dirs = fold_dirs(run_dir)
    cfg = fold_config(dirs[0])
    root = Path(cfg.data.root)
    points = np.asarray(read_landmarks(dirs[0] / "landmarks.json").points)
    train_ds = open_split(root, train_split(root), scale=cfg.data.scale, skip_bad=cfg.data.skip_bad)
    nets = [trained_nets(fold_config(d), d, train_ds, points) for d in dirs]
    # Every fold's nets, and every member of a fold's ensemble, weigh alike in the averages.
    det_vars, lm_vars = (stack_variables([s.variables for fold in nets for s in fold[i].states]) for i in (0, 1))

    names, qs, ts, summary = [], [], [], {"folds": len(dirs), "splits": {}}
    for split in TEST_SPLITS[detect_layout(root)]:
        try:
            ds = open_split(root, split, scale=cfg.data.scale, skip_bad=cfg.data.skip_bad)
        except JaxposeInputError as e:
            log.info("no %s split: %s", split, e)
            continue
        pred = predict_split(cfg, ds, points, det_vars, lm_vars, progress)
        names += ds.filenames
        qs.append(pred["q"])
        ts.append(pred["t"])
        bad = [ds.filenames[i] for i in np.flatnonzero(~pred["readable"])]
        if bad:
            log.warning("%d unreadable image(s) in %s get an uninformed pose, e.g. %s", len(bad), split, bad[0])
        # Every image needs a row: an invalid pose is written as it is, and counted.
        invalid = [ds.filenames[i] for i in np.flatnonzero(pred["readable"] & ~pred["valid"])]
        if invalid:
            log.warning("%d pose(s) in %s are flagged invalid (pose.valid_*), e.g. %s", len(invalid), split, invalid[0])
        summary["splits"][split] = {"n_images": len(ds), "unreadable": len(bad), "invalid_poses": len(invalid)}
    if not names:
        raise JaxposeInputError(f"{root}: no test split ({', '.join(TEST_SPLITS[detect_layout(root)])})")
    write_submission(out, names, np.concatenate(qs), np.concatenate(ts))
    summary["submission"] = str(out)
    labels = root / HELD_OUT_LABELS
    if labels.exists():
        summary["scores"] = score(str(labels), str(out))
    atomic_write_json(out.with_suffix(".json"), summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a cv_fold run folder (one fold, or --fold all)")
    parser.add_argument("--out", default=None, help="submission CSV (default: <run>/submission.csv)")
    parser.add_argument("--no-progress", action="store_true", help="hide the prediction passes' progress bars")
    args = parse_args(parser, argv)
    jax.config.update("jax_enable_x64", True)
    run_dir = Path(args.run)
    out = Path(args.out) if args.out else run_dir / "submission.csv"
    return run_and_report(lambda: run(run_dir, out, not args.no_progress))


if __name__ == "__main__":
    sys.exit(main())
