"""Settings of the models, heatmaps, detector and training (sections ``model``,
``heatmaps``, ``detector``, ``train``). Defaults are the paper's (W32, 768x768, 180 epochs)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from jaxpose.errors import JaxposeInputError, check_count, check_number
from jaxpose.models.hrnet import INPUT_MULTIPLE, check_head_channels, check_upsample



@dataclasses.dataclass(frozen=True)
class ModelConfig:
    width: int = 32  # channels of the highest-resolution branch (18, 32, 48 official)
    stem_channels: int = 64  # of the two stride-2 stem convs (64 official)
    stage1_planes: int = 64
    stage1_blocks: int = 4
    stage_modules: tuple[int, ...] = (1, 4, 3)  # modules of stages 2, 3, 4
    stage_blocks: tuple[int, ...] = (4, 4, 4)  # basic blocks per branch in those stages
    # More basic blocks on the last stage's lowest-resolution branch (1/32 of the input), in
    # each of its modules: depth where a 128-px crop is 4x4 pixels (0 official).
    lowest_branch_blocks: int = 0
    # full: the paper's input-resolution heatmaps; concat: HRNetV2's all-branch features, 1/4 res
    head: Literal["quarter", "full", "concat"] = "full"
    head_channels: int = 32  # the concat head's features; the full head's 1x1 conv (then half: 32 -> 16)
    upsample: int = 0  # stride-2 transposed convs ending a quarter / concat head (1: maps at 1/2)
    # Kernel initialisation: the official N(0, 0.001), or He (faster from scratch on small data).
    init: Literal["official", "he"] = "official"
    dtype: Literal["float32", "bfloat16"] = "float32"
    # cpu: 1x1 convs as matmuls (their kernel gradients alone run 1.7-17x faster on XLA's CPU
    # backend); auto: cpu on the CPU backend only; xla: XLA's own convs. The quick config
    # takes auto (its two trainings 1.32x faster on the AMD VM, W32's step 1.10x there); xla
    # stays the default: the Intel host measured the quick nets' whole steps at 0.82x / 0.88x
    # with cpu under load ~18 (docs/results.md, "2026-12-17 23:50", "2026-12-18 00:50").
    conv_path: Literal["auto", "xla", "cpu"] = "xla"
    # The head's stride-2 transposed convs: subpixel computes each as a stride-1 3x3 conv and a
    # depth-to-space (the same maths, parameters and checkpoints; value and gradients at the
    # quick landmark net's head 45 -> 7 ms a step on this CPU, jaxpose.models.conv); xla: XLA's
    # input-dilated conv; auto: subpixel on the CPU backend, xla elsewhere.
    up2_path: Literal["auto", "xla", "subpixel"] = "auto"
    # Residual blocks' outputs: stored writes each to memory once, where XLA's CPU fusion would
    # recompute the chain of earlier blocks' batch norms, adds and ReLUs in every consumer (the
    # same maths; bench_train --against-torch: W32 train step 0.69 -> 1.46 images/s, the quick
    # detector's 31.0 -> 34.1, docs/results.md "2026-12-17 10:15"; jaxpose.models.conv); fused:
    # XLA's choice; auto: stored on the CPU backend, fused elsewhere.
    block_outputs: Literal["auto", "stored", "fused"] = "auto"

    def __post_init__(self):
        if not self.stem_channels >= 1:
            raise JaxposeInputError(f"stem_channels must be >= 1, got {self.stem_channels!r}")
        check_count("model.lowest_branch_blocks", self.lowest_branch_blocks, 0)
        try:
            check_upsample(self.head, self.upsample)
            check_head_channels(self.head_channels)
        except ValueError as e:
            raise JaxposeInputError(str(e)) from e


@dataclasses.dataclass(frozen=True)
class HeatmapConfig:
    input_size: int = 768  # square crop fed to the landmark net
    margin: float = 1.25  # crop side / larger side of the box
    sigma: float = 2.0  # target Gaussian, heatmap pixels (authors' code 2, paper text 1)
    # mse: the paper's eq. (2). softmax_kl: each map a distribution over its pixels (spatial
    # softmax), KL from the normalised target; the net's maps are then that softmax x 2 pi sigma^2.
    loss: Literal["mse", "softmax_kl"] = "mse"
    decoder: Literal["soft_argmax", "soft_argmax_window", "argmax_quarter", "dark"] = "argmax_quarter"
    beta: float = 1.0  # soft-argmax sharpening power (>= 1)
    radius: int = 6  # soft-argmax window, heatmap pixels
    dark_blur_sigma: float = 2.0  # DARK's smoothing (0: none)
    # Weight of an integral-regression term added to eq. (2): the mean L1 distance (heatmap
    # pixels) between the decoder's coordinates and the target, over the visible landmarks.
    # It needs a differentiable decoder (soft_argmax or soft_argmax_window); 0 is the paper.
    coord_weight: float = 0.0
    # Each landmark's weight in the heatmap loss, one per landmark in the order of the
    # landmarks file (empty: all 1). Tango's 180-degree turn about the panel normal maps the
    # body's corners onto each other; only the antennas tell it apart.
    landmark_weights: tuple[float, ...] = ()
    # Extra prediction passes, each on crops around the box of the previous pass's landmarks
    # (the box rule of the ground truth), so detector errors in centre and size are corrected
    # by the landmark net itself. 0 is the paper (one pass on the detector's boxes).
    recrop: int = 0
    # Crop side / larger side of the (checked) detector box in the first pass (None: ``margin``). With
    # re-crops a looser first crop lets a satellite whose box is too small be seen whole, and
    # the later passes (at ``recrop_margin``) tighten it again. A list runs one chain of passes
    # per value, and RANSAC gets the candidates of every chain: the chains see the satellite
    # at other scales, so their errors differ.
    first_margin: float | tuple[float, ...] | None = None
    # Crop side / larger side of the previous landmarks' box in the re-crop passes (None:
    # ``margin``, the training crops' margin).
    recrop_margin: float | None = None
    # In-plane turn (degrees) of every crop of each chain of passes, one value per chain of
    # ``first_margin`` (empty: none turned). A turned chain shows the net the satellite at
    # another angle, so its mistakes differ from an upright chain's.
    chain_rotation_deg: tuple[float, ...] = ()
    # Points per landmark handed to RANSAC: the decoder's, then the next local maxima of at
    # least candidate_min_ratio of the top peak (jaxpose.heatmaps.peak_candidates). 1 is the
    # paper (one point per landmark).
    candidates: int = 1
    candidate_min_ratio: float = 0.1
    # Test-time rotations: the heatmaps are the mean over the crop turned by 0, 90, 180, 270
    # degrees (4) or 0 and 180 (2), each turned back; a quarter turn of a square crop is exact
    # on the heatmap grid. 1 is the paper (one forward pass per crop).
    test_rotations: Literal[1, 2, 4] = 1
    # View voters: the first chain run again view by view, each of its test_rotations views a
    # chain of passes of its own (one view, re-cropped on its own landmarks) whose pose votes
    # on the attitude with the pooled one (jaxpose.pose.vote, pose.vote_tol_rad): the net
    # turns the satellite on different images in different views. Needs test_rotations > 1.
    view_voters: bool = False

    def __post_init__(self):
        _check_input_side("heatmaps.input_size", self.input_size)
        check_number("heatmaps.coord_weight", self.coord_weight, 0, low_ok=True)
        check_number("heatmaps.sigma", self.sigma, 0)
        check_number("heatmaps.beta", self.beta, 1, low_ok=True)
        check_number("heatmaps.dark_blur_sigma", self.dark_blur_sigma, 0, low_ok=True)
        check_count("heatmaps.radius", self.radius, 1)
        check_count("heatmaps.recrop", self.recrop, 0)
        check_count("heatmaps.candidates", self.candidates, 1)
        for key in ("first_margin", "chain_rotation_deg", "landmark_weights"):  # lists from Python, not the config loader
            if isinstance(getattr(self, key), list):
                object.__setattr__(self, key, tuple(getattr(self, key)))
        if self.first_margin == ():
            raise JaxposeInputError("heatmaps.first_margin: an empty list runs no pass; give a number, a list or null")
        if self.chain_rotation_deg and len(self.chain_rotation_deg) != len(self.chain_margins):
            raise JaxposeInputError(
                f"heatmaps.chain_rotation_deg {list(self.chain_rotation_deg)}: one turn per chain of "
                f"heatmaps.first_margin {list(self.chain_margins)} (or none)"
            )
        if not all(isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w > 0
                   for w in self.landmark_weights):
            raise JaxposeInputError(f"heatmaps.landmark_weights must be positive numbers, got {list(self.landmark_weights)}")
        if not all(math.isfinite(r) for r in self.chain_rotation_deg):
            raise JaxposeInputError(f"heatmaps.chain_rotation_deg must be finite, got {list(self.chain_rotation_deg)}")
        for key in ("margin", "first_margin", "recrop_margin"):
            value = getattr(self, key)
            for v in value if isinstance(value, tuple) else (value,):
                if v is not None and not 0 < v < float("inf"):
                    raise JaxposeInputError(f"heatmaps.{key} must be a positive number, got {value!r}")
        if self.test_rotations not in (1, 2, 4):
            raise JaxposeInputError(f"heatmaps.test_rotations must be 1, 2 or 4, got {self.test_rotations!r}")
        if self.view_voters and self.test_rotations == 1:
            raise JaxposeInputError(
                "heatmaps.view_voters needs heatmaps.test_rotations 2 or 4: one view would vote as the first chain"
            )
        if not 0 < self.candidate_min_ratio <= 1:
            raise JaxposeInputError(f"heatmaps.candidate_min_ratio must be in (0, 1], got {self.candidate_min_ratio!r}")

    @property
    def chain_margins(self) -> tuple[float, ...]:
        """The first pass's margin of each chain of prediction passes (``first_margin``)."""
        if self.first_margin is None:
            return (self.margin,)
        return self.first_margin if isinstance(self.first_margin, tuple) else (self.first_margin,)

    @property
    def chain_rotations(self) -> tuple[float, ...]:
        """The in-plane turn (degrees) of each chain's crops (``chain_rotation_deg``)."""
        return self.chain_rotation_deg or (0.0,) * len(self.chain_margins)

    @property
    def voter_rotations(self) -> tuple[float, ...]:
        """The in-plane turn (degrees) of each view voter's chain (``view_voters``): the first
        chain's turn plus each test view's; empty without voters."""
        if not self.view_voters:
            return ()
        return tuple(self.chain_rotations[0] + 360.0 * i / self.test_rotations for i in range(self.test_rotations))

    @property
    def points_per_landmark(self) -> int:
        """How many points per landmark the prediction hands to RANSAC: ``candidates`` per chain."""
        return self.candidates * len(self.chain_margins)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    scale_sigma: float = 0.25
    scale_max: float = 0.25  # scale clipped to 1 -+ this
    rotation_sigma_deg: float = 30.0
    rotation_max_deg: float = 60.0
    rotation_prob: float = 0.6
    box_shift_sigma: float = 0.05  # box centre jitter, fraction of the box side
    brightness: float = 0.2  # added, image range [0, 1]
    contrast: float = 0.2  # factor 1 -+ this about the mean


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """Training images drawn in proportion to a weight from their ground truth, with
    replacement, the same number of samples per epoch as without: the views where the net errs
    most are seen more often. ``side_view_weight`` for views within ``side_view_cos`` of
    edge-on to the body axis ``view_axis`` (|cos(view, axis)| < side_view_cos), and
    ``small_box_weight`` for ground-truth boxes whose larger side is under ``small_box_px``;
    the two multiply. Both 1: each image once per epoch, in a shuffled order."""

    side_view_weight: float = 1.0
    side_view_cos: float = 0.3
    view_axis: tuple[float, ...] = (0.0, 0.0, 1.0)  # body frame; Tango's: the solar panel's normal
    small_box_weight: float = 1.0
    small_box_px: float = 96.0

    def __post_init__(self):
        check_number("sampling.side_view_weight", self.side_view_weight, 0)
        check_number("sampling.small_box_weight", self.small_box_weight, 0)
        check_number("sampling.small_box_px", self.small_box_px, 0)
        if not 0 < self.side_view_cos <= 1:
            raise JaxposeInputError(f"sampling.side_view_cos must be in (0, 1], got {self.side_view_cos!r}")
        axis = tuple(self.view_axis)
        if len(axis) != 3 or not all(math.isfinite(a) for a in axis) or not any(axis):
            raise JaxposeInputError(f"sampling.view_axis must be a non-zero 3-vector, got {list(axis)}")
        object.__setattr__(self, "view_axis", tuple(float(a) for a in axis))

    @property
    def uniform(self) -> bool:
        return self.side_view_weight == 1 and self.small_box_weight == 1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    fold: int = 1  # held out, 1..data.n_folds
    epochs: int = 180
    batch_size: int = 32  # global, over all devices and hosts
    lr: float = 1e-3
    lr_step_epochs: tuple[float, ...] = (120, 170)
    lr_factor: float = 0.1
    # "step": the paper's (lr_step_epochs, lr_factor); "cosine": half a cosine from lr to 0 over
    # the run (lr_step_epochs, lr_factor unused). Either after warmup_epochs of linear warm-up.
    lr_schedule: Literal["step", "cosine"] = "step"
    warmup_epochs: float = 0.0
    augment: AugmentConfig = AugmentConfig()
    sampling: SamplingConfig = SamplingConfig()
    checkpoint_every: int = 1000  # steps
    keep_checkpoints: int = 2
    workers: int = 4  # loader threads
    prefetch: int = 4  # batches in flight
    log_every: int = 20  # steps between JSONL records
    # After the last step, each BatchNorm's statistics become the mean of its batch statistics
    # over this many training samples (train-mode passes at the training batch size and
    # augmentation: "precise BN"), instead of the running averages, which momentum 0.9 keeps
    # over the last ~20 batches. 0: the running averages (the paper's). Computed once after
    # training and stored beside the checkpoints (jaxpose.train.loop).
    bn_stats_images: int = 0
    # This many nets trained alike but for their seeds (seed, seed + 1, ...), their heatmaps (or
    # the detector's maps) averaged at prediction, as the paper averages its fold models (not in
    # the paper for one fold). Each costs one more training and one more forward pass per crop.
    ensemble: int = 1
    # The net predicts with an exponential moving average of its weights and BN statistics,
    # updated after every step with this decay (at most (1 + t) / (10 + t) at step t); it
    # averages over ~1 / (1 - decay) steps. 0: the last step's weights (the paper's). The
    # checkpoints hold the average beside the training weights.
    ema_decay: float = 0.0

    def __post_init__(self):
        # The name alone: this section is ``train`` or ``detector.train``.
        check_count("bn_stats_images", self.bn_stats_images, 0)
        if not (isinstance(self.ema_decay, (int, float)) and 0 <= self.ema_decay < 1):
            raise JaxposeInputError(f"ema_decay must be in [0, 1) (0: no moving average), got {self.ema_decay!r}")
        check_count("ensemble", self.ensemble, 1)
        if 0 < self.bn_stats_images < self.batch_size:
            raise JaxposeInputError(
                f"bn_stats_images = {self.bn_stats_images} holds no batch of batch_size = {self.batch_size}: "
                "give at least one batch, or 0 for the running averages"
            )


def _input_side(value) -> bool:
    """A side HRNet takes: a positive integer multiple of its total stride (a float such as
    256.0 from a Python caller would pass the arithmetic and fail at the first reshape)."""
    return isinstance(value, int) and value >= INPUT_MULTIPLE and value % INPUT_MULTIPLE == 0


def _check_input_side(name: str, value) -> None:
    if not _input_side(value):
        raise JaxposeInputError(f"{name} must be a positive multiple of {INPUT_MULTIPLE} (HRNet's strides), got {value!r}")


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    model: ModelConfig = ModelConfig(width=18, head="quarter")
    train: TrainConfig = TrainConfig(epochs=60, batch_size=16)
    input_size: int = 512  # the window's width: the full image, letterboxed into it
    # The window's height (a multiple of 32 for HRNet); None: a square window. A window of
    # the image's aspect (256 x 160 for SPEED's 1.6) wastes none of its pixels on padding.
    input_height: int | None = None
    # Loss of the centre heatmap: "mse" (per-pixel, eq. (2)) or "softmax_kl" (the map as a
    # distribution over its pixels: one centre per image, of loss order one).
    loss: Literal["mse", "softmax_kl"] = "mse"
    sigma: float = 2.0  # centre heatmap, heatmap pixels
    # The centre term is a per-pixel mean (~1e-2 for an empty map); a larger size weight lets
    # the size loss drown it and the centre is not learned.
    size_weight: float = 0.02
    radius: int = 6  # centre soft-argmax window, heatmap pixels (3 sigma)
    # Test-time mirror images: the maps are the mean over the image and its left-right (2),
    # or left-right, up-down and doubly (4) mirrored copies, each mirrored back. 1: one pass.
    test_flips: Literal[1, 2, 4] = 1
    # Boxes per image from the centre map's peaks (decode_box_candidates; 1: its top peak
    # alone). With more, the landmark net checks them (tasks.choose_boxes): a lesser peak's
    # box replaces the top one's where the net's mean confidence on its crop is
    # ``box_switch_ratio`` times higher.
    box_candidates: int = 1
    box_nms_radius: float = 6.0  # heatmap pixels (of the training window) around an earlier peak that the next skips
    box_switch_ratio: float = 2.0
    # Each candidate's check score times its centre-map peak (the detector's confidence) to
    # this power before the switch rule compares them: the two kinds of evidence together. A
    # lesser peak (median 0.004-0.06 on quick fold 1, against 0.82 for the top one) must then score
    # far higher on the check to win, and where the net's confidence is low on a small
    # satellite it does not lose to clouds. 0: the check's score alone.
    box_confidence_power: float = 0.0
    # Passes of that check, one view each: 1 scores the first crop around each box; more
    # re-crop around the landmarks of the pass before (as the chains of heatmaps.recrop do) and
    # score the last pass, where a box beside or on part of the satellite has moved onto all of
    # it. The chains then start from the box that pass cropped around.
    box_check_passes: int = 1
    # Further windows (width, height, multiples of 32) the detector predicts at, each giving
    # box_candidates boxes after the training window's, for the landmark net's check. A
    # larger window shows a small satellite over clouds at more pixels (and a close one at
    # more than training showed). The net's sizes are fractions of its training window's
    # width, and are decoded as such.
    test_windows: tuple[tuple[int, int], ...] = ()

    def __post_init__(self):
        _check_input_side("detector.input_size", self.input_size)
        check_number("detector.sigma", self.sigma, 0)
        check_number("detector.size_weight", self.size_weight, 0, low_ok=True)
        check_count("detector.radius", self.radius, 1)
        check_number("detector.box_confidence_power", self.box_confidence_power, 0, low_ok=True)
        if self.input_height is not None:
            _check_input_side("detector.input_height", self.input_height)
        try:  # lists from Python, not the config loader
            windows = tuple(tuple(w) for w in self.test_windows)
        except TypeError:
            windows = None
        if windows is None or not all(len(w) == 2 and all(map(_input_side, w)) for w in windows):
            raise JaxposeInputError(
                f"detector.test_windows: a list of windows, each [width, height], two positive multiples of "
                f"{INPUT_MULTIPLE} (HRNet's strides); got {self.test_windows!r}"
            )
        if len(set(windows)) < len(windows) or self.window in windows:
            raise JaxposeInputError(f"detector.test_windows {[list(w) for w in windows]}: a window repeats, or is "
                                    f"the training window {list(self.window)}")
        object.__setattr__(self, "test_windows", windows)
        if self.test_flips not in (1, 2, 4):
            raise JaxposeInputError(f"detector.test_flips must be 1, 2 or 4, got {self.test_flips!r}")
        check_count("detector.box_candidates", self.box_candidates, 1)
        check_number("detector.box_nms_radius", self.box_nms_radius, 0)
        check_number("detector.box_switch_ratio", self.box_switch_ratio, 1, low_ok=True)
        check_count("detector.box_check_passes", self.box_check_passes, 1)

    @property
    def window(self) -> tuple[int, int]:
        """(width, height) of the detector's input."""
        return (self.input_size, self.input_size if self.input_height is None else self.input_height)

    @property
    def prediction_windows(self) -> tuple[tuple[int, int], ...]:
        """The windows the detector predicts at: its training window, then ``test_windows``."""
        return (self.window,) + self.test_windows

    @property
    def n_boxes(self) -> int:
        """Box candidates per image: ``box_candidates`` from each prediction window."""
        return self.box_candidates * len(self.prediction_windows)


# Changing these between a run and its resume does not change the trained weights (conv_path,
# up2_path, block_outputs: the same maths, up to float rounding; bn_stats_images acts after the
# last step).
RUNTIME_FIELDS = (
    "checkpoint_every", "keep_checkpoints", "workers", "prefetch", "log_every", "recrop", "candidates", "candidate_min_ratio",
    "first_margin", "recrop_margin", "chain_rotation_deg", "test_rotations", "view_voters", "test_flips",
    "box_candidates", "box_nms_radius", "box_switch_ratio", "box_confidence_power", "box_check_passes", "test_windows",
    "conv_path", "up2_path", "block_outputs", "cache_mb", "bn_stats_images",
)
