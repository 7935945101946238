"""Generate the synthetic SPEED-format dataset.

    python -m experiments.make_synthetic --out data/synthetic --n 1200 --seed 0 --scale 0.25

Rerunning with the same arguments after an interruption finishes the set (images already
on disk are kept: same seed, same image). Prints a one-line JSON summary at the end;
exits with status 2 and a one-line error for bad arguments or a folder holding another set.
"""

from __future__ import annotations

import argparse
import sys

from experiments import cli
from experiments.cli import run_and_report
from jaxpose.data.synthetic import write_dataset


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.make_synthetic",
        description="Render a synthetic Tango dataset in the SPEED layout (train.json, test.json, "
        "test_labels.json, images/{train,test}/, camera.json, landmarks_2d.json, synthetic_meta.json).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", default="data/synthetic", help="output folder (created; resumed if it holds the same set)")
    p.add_argument("--n", type=int, default=1200, help="total number of images, train + test")
    p.add_argument("--seed", type=int, default=0, help="random seed; each image is a function of (seed, split, index)")
    p.add_argument(
        "--scale",
        type=float,
        default=0.25,
        help="image size relative to SPEED's 1920x1200 (0.25 gives 480x300); camera.json is scaled to match",
    )
    p.add_argument("--test-fraction", type=float, default=0.2, help="fraction of the images in the test split")
    p.add_argument(
        "--click-sigma",
        type=float,
        default=1.0,
        help="std. dev. of the simulated hand clicks in landmarks_2d.json, in full-resolution (1920x1200) pixels, "
        "as a person would click real SPEED images; scaled with the images",
    )
    p.add_argument(
        "--workers", type=int, default=0, help="rendering processes (0: one per CPU core for 200 images or more); the images do not depend on it"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return cli.parse_args(p, argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    return run_and_report(
        lambda: write_dataset(
            args.out,
            n=args.n,
            seed=args.seed,
            scale=args.scale,
            test_fraction=args.test_fraction,
            click_sigma_px=args.click_sigma,
            progress=not args.no_progress,
            workers=args.workers,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
