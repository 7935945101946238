"""SPEED / SPEED+ readers, the synthetic SPEED-format set, folds and visibility."""

from jaxpose.data.folds import fold_indices, in_frame
from jaxpose.data.speed import (
    Labels, PoseDataset, Sample, detect_layout, open_split, open_training_split, read_labels,
    train_split,
)

__all__ = [
    "Labels",
    "PoseDataset",
    "Sample",
    "detect_layout",
    "fold_indices",
    "in_frame",
    "open_split",
    "open_training_split",
    "read_labels",
    "train_split",
]
