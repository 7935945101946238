"""Heatmap targets, the paper's loss and sub-pixel decoders."""

from jaxpose.heatmaps.decoders import (
    DIFFERENTIABLE_DECODERS,
    argmax_quarter,
    dark,
    decode_to_image,
    make_decoder,
    peak_candidates,
    peak_confidence,
    soft_argmax,
    window_to_image,
)
from jaxpose.heatmaps.loss import (
    HEATMAP_LOSSES,
    coordinate_l1,
    heatmap_loss,
    heatmap_mse,
    output_maps,
    softmax_kl,
    softmax_maps,
)
from jaxpose.heatmaps.targets import gaussian_heatmaps, heatmap_to_input, input_to_heatmap

__all__ = [
    "DIFFERENTIABLE_DECODERS",
    "HEATMAP_LOSSES",
    "coordinate_l1",
    "argmax_quarter",
    "dark",
    "decode_to_image",
    "gaussian_heatmaps",
    "heatmap_loss",
    "heatmap_mse",
    "heatmap_to_input",
    "input_to_heatmap",
    "make_decoder",
    "output_maps",
    "peak_candidates",
    "peak_confidence",
    "soft_argmax",
    "softmax_kl",
    "softmax_maps",
    "window_to_image",
]
