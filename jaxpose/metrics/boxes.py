"""Box scores. Boxes are (x_min, y_min, x_max, y_max) in 0-based pixels."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry.boxes import box_iou


def iou_report(boxes_gt, boxes) -> dict:
    if len(boxes_gt) == 0:  # every mean and median would be NaN
        raise JaxposeInputError("iou_report: no boxes to score")
    iou = np.asarray(box_iou(jnp.asarray(boxes_gt), jnp.asarray(boxes)))
    # A box under IoU 0.5 misses the satellite for the crop that follows it.
    return {"iou_mean": float(np.mean(iou)), "iou_median": float(np.median(iou)), "iou_below_half": float(np.mean(iou < 0.5))}
