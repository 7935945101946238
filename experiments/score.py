"""Score a Kelvins submission CSV against SPEED-format labels.

    python -m experiments.score --gt data/synthetic/test_labels.json --pred submission.csv

Prints one JSON object: KPEC S, S_R, S_T, the SPEC2021 variant, and the paper's E_R / E_T
means and medians. Rows of the CSV for images not in the labels (e.g. real_test rows when
scoring test) are ignored; a labelled image without a row is an error.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from experiments.cli import parse_args, run_and_report
from jaxpose.data import read_labels
from jaxpose.errors import JaxposeInputError
from jaxpose.metrics import pose_report, read_submission


def score(gt_path: str, pred_path: str) -> dict:
    labels = read_labels(gt_path, labelled=True)
    pred = read_submission(pred_path)
    missing = [f for f in labels.filenames if f not in pred]
    if missing:
        raise JaxposeInputError(
            f"{pred_path}: no prediction for {len(missing)} labelled image(s) of {gt_path}, e.g. {missing[0]!r}"
        )
    q = np.stack([pred[f][0] for f in labels.filenames])
    t = np.stack([pred[f][1] for f in labels.filenames])
    report = pose_report(labels.q, labels.t, q, t)
    report["n_unscored_rows"] = len(pred) - len(labels.filenames)
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gt", required=True, help="label JSON (train.json format: filename, q_vbs2tango, r_Vo2To_vbs_true)")
    parser.add_argument("--pred", required=True, help="submission CSV: filename,q0,q1,q2,q3,x,y,z per row, no header")
    args = parse_args(parser, argv)
    jax.config.update("jax_enable_x64", True)  # scores to the digits the other commands report
    return run_and_report(lambda: score(args.gt, args.pred))


if __name__ == "__main__":
    sys.exit(main())
