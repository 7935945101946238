"""Triangulate the landmark model from hand annotations on training images (paper §3.1).

    python -m experiments.triangulate [--config configs/default.yaml] [--set ...] [--out PATH]

Reads ``landmarks.annotations`` (relative to ``data.root``) and the poses of the annotated
images from the training labels, triangulates every landmark (DLT, then Levenberg-Marquardt),
prints the reprojection RMS per landmark and writes ``landmarks.json`` (metres, body frame).
The last stdout line is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from experiments.cli import parse_args, run_and_report
from jaxpose.config import add_config_arguments, load_config
from jaxpose.data import open_split, train_split
from jaxpose.data.synthetic import SYNTHETIC_META
from jaxpose.errors import JaxposeInputError
from jaxpose.landmarks import read_annotations, triangulate, write_landmarks


def annotation_path(cfg) -> Path:
    """``landmarks.annotations``, relative to ``data.root`` unless absolute."""
    path = Path(cfg.landmarks.annotations)
    return path if path.is_absolute() else Path(cfg.data.root) / path


def run(cfg, out: Path) -> dict:
    root = Path(cfg.data.root)
    ann_path = annotation_path(cfg)
    train = open_split(root, train_split(root), skip_bad=cfg.data.skip_bad)
    ann = read_annotations(ann_path)
    index = {f: i for i, f in enumerate(train.filenames)}
    unknown = [f for f in ann.filenames if f not in index]
    if unknown:
        raise JaxposeInputError(f"{ann_path}: annotated image {unknown[0]!r} is not in the training labels")
    rows = np.array([index[f] for f in ann.filenames])
    # Annotations are clicks on the stored images, so the native (unscaled) camera applies.
    lm = triangulate(
        ann,
        train.q[rows],
        train.t[rows],
        train.native_camera,
        min_views=cfg.landmarks.min_views,
        min_ray_angle_deg=cfg.landmarks.min_ray_angle_deg,
        max_steps=cfg.landmarks.max_steps,
    )
    write_landmarks(out, lm, annotations=str(ann_path), n_images=len(ann.filenames))
    print(f"{'landmark':<12} {'x':>9} {'y':>9} {'z':>9}  views  rms_px")
    for name, p, n, r in zip(lm.names, lm.points, lm.n_views, lm.rms_px):
        print(f"{name:<12} {p[0]:9.5f} {p[1]:9.5f} {p[2]:9.5f}  {int(n):5d}  {r:6.3f}")
    summary = {
        "out": str(out),
        "n_images": len(ann.filenames),
        "n_landmarks": len(lm.names),
        "rms_px_mean": float(np.mean(lm.rms_px)),
        "rms_px_max": float(np.max(lm.rms_px)),
    }
    # A synthetic set records the model it was rendered from: report how close we came.
    meta = root / SYNTHETIC_META
    if meta.is_file():
        model = np.asarray(json.loads(meta.read_text()).get("landmarks_m", []), dtype=np.float64)
        if model.shape == lm.points.shape:
            err_mm = 1000 * np.linalg.norm(lm.points - model, axis=1)
            summary |= {"err_mm_vs_model_mean": float(err_mm.mean()), "err_mm_vs_model_max": float(err_mm.max())}
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(parser)
    parser.add_argument("--out", default="runs/landmarks/landmarks.json", help="where to write landmarks.json")
    args = parse_args(parser, argv)
    jax.config.update("jax_enable_x64", True)
    return run_and_report(lambda: run(load_config(args.config, args.overrides), Path(args.out)))


if __name__ == "__main__":
    sys.exit(main())
