"""Heatmap targets, the paper's loss and sub-pixel decoders."""

from jaxpose.heatmaps.decoders import (
    argmax_quarter,
    dark,
    decode_to_image,
    make_decoder,
    peak_confidence,
    soft_argmax,
)
from jaxpose.heatmaps.loss import heatmap_mse
from jaxpose.heatmaps.targets import gaussian_heatmaps, heatmap_to_input, input_to_heatmap

__all__ = [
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
