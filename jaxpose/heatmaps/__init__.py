"""Heatmap targets, the paper's loss and sub-pixel decoders."""

from jaxpose.heatmaps.decoders import (
    DIFFERENTIABLE_DECODERS,
    argmax_quarter,
    dark,
    decode_to_image,
    make_decoder,
    peak_confidence,
    soft_argmax,
)
from jaxpose.heatmaps.loss import coordinate_l1, heatmap_mse
from jaxpose.heatmaps.targets import gaussian_heatmaps, heatmap_to_input, input_to_heatmap

__all__ = [
    "DIFFERENTIABLE_DECODERS",
    "coordinate_l1",
    "argmax_quarter",
    "dark",
    "decode_to_image",
    "gaussian_heatmaps",
    "heatmap_mse",
    "heatmap_to_input",
    "input_to_heatmap",
    "make_decoder",
    "peak_confidence",
    "soft_argmax",
]
