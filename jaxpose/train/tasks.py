"""What the loop trains: the landmark net on box crops, and the detector on whole images.

A ``Task`` bundles the model, a sample function for the loader threads (NumPy/cv2: read,
crop, geometric jitter) and a loss on the device. Targets are built on the device from the
landmarks in window pixels, so only uint8 crops and a few coordinates cross to it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, UInt8
from tqdm import tqdm

from jaxpose.data import PoseDataset, in_frame
from jaxpose.data.crops import CropJitter, apply_affine, invert_affine, jittered_affine, sample_jitter, warp_crop
from jaxpose.distributed import is_writer
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.heatmaps import (
    DIFFERENTIABLE_DECODERS,
    coordinate_l1,
    decode_to_image,
    gaussian_heatmaps,
    heatmap_loss,
    input_to_heatmap,
    make_decoder,
    output_maps,
    peak_candidates,
    window_to_image,
)
from jaxpose.landmarks import landmark_boxes, project_landmarks
from jaxpose.models import DETECTOR_OUTPUTS, build_hrnet, decode_box_candidates, decode_boxes, detector_loss, detector_maps
from jaxpose.config import Config
from jaxpose.train.config import AugmentConfig, HeatmapConfig, SamplingConfig
from jaxpose.train.ensemble import ensemble_heatmaps
from jaxpose.train.loader import SampleFn, evaluation_batches
from jaxpose.train.sampling import sampling_weights


@dataclasses.dataclass(frozen=True)
class Truth:
    """Ground truth of a dataset: landmarks (full-image pixels), in-frame flags, boxes."""

    uv: np.ndarray  # (n, k, 2)
    visible: np.ndarray  # (n, k) bool
    boxes: np.ndarray  # (n, 4)


def ground_truth(ds: PoseDataset, points: np.ndarray, margin: float) -> Truth:
    uv, visible = project_landmarks(jnp.asarray(points), jnp.asarray(ds.q), jnp.asarray(ds.t), ds.camera)
    boxes = landmark_boxes(uv, ds.camera, margin)
    return Truth(np.asarray(uv), np.asarray(visible), np.asarray(boxes))


@dataclasses.dataclass(frozen=True, eq=False)  # identity: it holds arrays and closures
class Task:
    name: str
    model: nn.Module
    input_size: int  # the window's width
    sample: SampleFn
    loss: Callable[[Array, dict], Array]
    augment: AugmentConfig
    truth: Truth
    init: str = "official"  # kernel initialisation scheme (ModelConfig.init)
    input_height: int | None = None  # None: a square window
    # Per dataset image, how often training draws it (train.sampling); None: each once per epoch.
    weights: np.ndarray | None = None

    @property
    def window(self) -> tuple[int, int]:
        """(width, height) of the input window."""
        return (self.input_size, self.input_size if self.input_height is None else self.input_height)


def window_camera(window: tuple[int, int]) -> Camera:
    """The crop, (width, height), as an image of its own (for boxes clipped to the window)."""
    return Camera(np.eye(3), np.zeros(5), window[0], window[1])


def to_input(images: UInt8[Array, "b h w"]) -> Float[Array, "b h w 1"]:
    return images.astype(jnp.float32)[..., None] / 255.0


def _crop_sample(
    ds: PoseDataset, truth: Truth, i: int, box, window: tuple[int, int], margin: float, jitter: CropJitter
) -> dict:
    A = jittered_affine(np.asarray(box, np.float64), window, margin, jitter)
    uv = apply_affine(A, truth.uv[i])
    weight = truth.visible[i] & in_frame(uv, *window)
    return {
        "image": warp_crop(ds.load_image(i), A, window),
        "uv": uv.astype(np.float32),
        "weight": weight.astype(np.float32),
        "affine": A,
        "valid": np.float32(1.0),
    }


# The losses are values (frozen dataclasses) rather than closures: tasks built from equal
# settings -- every fold of a CV run, every test on one config -- then share the cached,
# compiled train step (jaxpose.train.loop keys its cache on the loss).
@dataclasses.dataclass(frozen=True)
class LandmarkLoss:
    """Eq. (2) (or ``softmax_kl``) on Gaussian targets, plus ``coord_weight`` x the decoded
    points' L1 error."""

    input_size: int
    heatmaps: HeatmapConfig

    def __call__(self, out: Float[Array, "b h w k"], batch: dict) -> Float[Array, ""]:
        hm = self.heatmaps
        centres = input_to_heatmap(batch["uv"], self.input_size / out.shape[2])
        target = gaussian_heatmaps(centres, out.shape[1], out.shape[2], hm.sigma).astype(out.dtype)
        weight = batch["weight"] * batch["valid"][:, None]
        if hm.landmark_weights:
            weight = weight * jnp.asarray(hm.landmark_weights, weight.dtype)
        value = heatmap_loss(hm.loss, out, target, weight)
        if hm.coord_weight:
            uv = config_decoder(hm)(output_maps(out, hm.loss, hm.sigma))
            value = value + hm.coord_weight * coordinate_l1(uv, centres, weight)
        return value


@dataclasses.dataclass(frozen=True)
class DetectorLoss:
    """Centre heatmap + log size, against the relaxed boxes of the landmarks in the window."""

    window: tuple[int, int]
    sigma: float
    size_weight: float
    margin: float
    loss: str = "mse"

    def __call__(self, out: Float[Array, "b h w 3"], batch: dict) -> Float[Array, ""]:
        boxes = landmark_boxes(batch["uv"], window_camera(self.window), self.margin)
        return detector_loss(out, boxes, self.window[0], self.sigma, self.size_weight, batch["valid"], self.loss)


def config_decoder(hm: HeatmapConfig):
    return make_decoder(hm.decoder, beta=hm.beta, radius=hm.radius, blur_sigma=hm.dark_blur_sigma)


def landmark_task(
    ds: PoseDataset, points: np.ndarray, cfg: Config, truth: Truth, boxes: np.ndarray | None = None,
    margin: float | None = None, rotation_deg: float = 0.0,
) -> Task:
    """Crops around ``boxes`` (default: the ground-truth boxes), jittered when training, of
    ``margin`` (default: ``heatmaps.margin``) times the box's larger side; the un-jittered
    (prediction) crops turned by ``rotation_deg``."""
    size, hm = cfg.heatmaps.input_size, cfg.heatmaps
    boxes = truth.boxes if boxes is None else boxes
    margin = hm.margin if margin is None else margin

    def sample(i: int, rng: np.random.Generator | None) -> dict:
        jitter = CropJitter(rotation_deg=rotation_deg) if rng is None else sample_jitter(rng, cfg.train.augment)
        return _crop_sample(ds, truth, i, boxes[i], (size, size), margin, jitter)

    task = landmark_training(cfg, len(points), sample, truth)
    return dataclasses.replace(task, weights=_weights(ds, truth, cfg.train.sampling))


def _weights(ds: PoseDataset, truth: Truth, sampling: SamplingConfig) -> np.ndarray | None:
    return None if sampling.uniform else sampling_weights(ds.q, ds.t, truth.boxes, sampling)


def landmark_training(cfg: Config, n_landmarks: int, sample: SampleFn | None = None, truth: Truth | None = None) -> Task:
    """The landmark net's model, loss and augmentation (``sample`` and ``truth`` may be None
    where nothing is loaded, as in the throughput benchmark)."""
    hm = cfg.heatmaps
    if hm.coord_weight and hm.decoder not in DIFFERENTIABLE_DECODERS:
        raise JaxposeInputError(
            f"heatmaps.coord_weight = {hm.coord_weight} needs a differentiable heatmaps.decoder "
            f"({', '.join(DIFFERENTIABLE_DECODERS)}), not {hm.decoder!r}"
        )
    if hm.landmark_weights and len(hm.landmark_weights) != n_landmarks:
        raise JaxposeInputError(
            f"heatmaps.landmark_weights gives {len(hm.landmark_weights)} weights for {n_landmarks} landmarks"
        )
    model = build_hrnet(cfg.model, n_landmarks)
    loss = LandmarkLoss(hm.input_size, hm)
    return Task("landmarks", model, hm.input_size, sample, loss, cfg.train.augment, truth, cfg.model.init)


def detector_task(ds: PoseDataset, cfg: Config, truth: Truth, window: tuple[int, int] | None = None) -> Task:
    """The whole image letterboxed into the window (the training one; another, for
    predictions only: the loss stays the training window's); boxes from the landmarks in it."""
    det = cfg.detector
    window = det.window if window is None else window
    full = np.array([-0.5, -0.5, ds.camera.width - 0.5, ds.camera.height - 0.5])

    def sample(i: int, rng: np.random.Generator | None) -> dict:
        jitter = CropJitter() if rng is None else sample_jitter(rng, det.train.augment)
        return _crop_sample(ds, truth, i, full, window, 1.0, jitter)

    task = dataclasses.replace(detector_training(cfg, sample, truth), weights=_weights(ds, truth, det.train.sampling))
    return task if window == det.window else dataclasses.replace(task, input_size=window[0], input_height=window[1])


def detector_boxes(
    ds: PoseDataset, cfg: Config, truth: Truth, variables: dict, indices: np.ndarray, ensemble: bool = False,
    candidates: bool = False, progress: bool = False,
):
    """(boxes, confidences, valid) of ``indices`` in full-image pixels: the top box at the
    training window ((n, 4), (n,)); with ``candidates``, ``detector.box_candidates`` boxes from
    each of ``detector.prediction_windows`` in turn ((n, n_boxes, 4), (n, n_boxes); box 0 is
    the top box). ``progress``: a bar per window."""
    det = cfg.detector
    run = det.train

    def bar(w):
        return f"detector boxes at {w[0]}x{w[1]}" if progress else None

    if not candidates:
        return predict_all(detector_task(ds, cfg, truth), cfg, variables, indices, run.batch_size, run.workers, ensemble,
                           progress=bar(det.window))
    per_window = [predict_all(detector_task(ds, cfg, truth, w), cfg, variables, indices, run.batch_size, run.workers,
                              ensemble, candidates=True, progress=bar(w)) for w in det.prediction_windows]
    boxes, conf = (np.concatenate([r[i] for r in per_window], axis=1) for i in (0, 1))
    return boxes, conf, np.logical_and.reduce([r[2] for r in per_window])


def detector_training(cfg: Config, sample: SampleFn | None = None, truth: Truth | None = None) -> Task:
    """The detector's model, loss and augmentation (see ``landmark_training``)."""
    det = cfg.detector
    loss = DetectorLoss(det.window, det.sigma, det.size_weight, cfg.landmarks.margin, det.loss)
    model = build_hrnet(det.model, DETECTOR_OUTPUTS)
    return Task(
        "detector", model, det.input_size, sample, loss, det.train.augment, truth, det.model.init, det.input_height
    )


def predictor(task: Task, cfg: Config, ensemble: bool = False, candidates: bool = False):
    """jit(variables, images, affines) -> the task's prediction in full-image pixels. With
    ``ensemble``, ``variables`` are stacked fold models whose outputs are averaged (§4.2).
    With ``candidates``, the landmark net gives ``heatmaps.candidates`` points per landmark
    ((b, k, c, 2) and (b, k, c) confidences; see ``peak_candidates``), the detector
    ``detector.box_candidates`` boxes per image ((b, n, 4) and (b, n); see
    ``decode_box_candidates``)."""
    det = cfg.detector
    # The detector's sizes are fractions of its training window's width, its peaks' spacing
    # is in that window's heatmap pixels: both scaled to the window it predicts at.
    nms_radius = det.box_nms_radius * task.input_size / det.input_size if task.name == "detector" else det.box_nms_radius
    return _predictor(
        task.name, task.model, task.input_size, cfg.heatmaps, det.radius, det.loss, det.sigma, det.test_flips,
        det.box_candidates if candidates else 1, nms_radius, det.input_size, ensemble, candidates,
    )


@functools.lru_cache(maxsize=8)
def _predictor(
    name: str, model: nn.Module, input_size: int, hm: HeatmapConfig, radius: int, det_loss: str, det_sigma: float,
    det_flips: int, n_boxes: int, box_nms_radius: float, size_unit: int, ensemble: bool, candidates: bool,
):
    """Cached on what the prediction depends on: crops from other boxes reuse the compilation."""

    # Raw outputs become heatmaps per model, before any ensemble average.
    if name == "landmarks":
        to_maps = lambda out: output_maps(out, hm.loss, hm.sigma)  # noqa: E731
    else:
        to_maps = lambda out: detector_maps(out, det_loss, det_sigma)  # noqa: E731

    def forward_once(variables, images):
        if ensemble:
            return ensemble_heatmaps(model, variables, to_input(images), to_maps)
        return to_maps(model.apply(variables, to_input(images), train=False))

    # Test-time views: their maps are averaged before decoding.
    views = quarter_turns(hm.test_rotations) if name == "landmarks" else mirrors(det_flips)

    def forward(variables, images):
        if len(views) == 1:
            return forward_once(variables, images)
        return view_mean(functools.partial(forward_once, variables), images, views)

    if name == "landmarks":
        decoder = config_decoder(hm)

        def predict(variables, images, affines):
            maps = forward(variables, images)
            if not candidates:
                return decode_to_image(decoder, maps, affines, input_size)
            uv, conf = peak_candidates(maps, decoder, hm.candidates, hm.radius, hm.candidate_min_ratio, hm.beta)
            return window_to_image(uv, affines, input_size / maps.shape[2]), conf

    else:

        def predict(variables, images, affines):
            out = forward(variables, images)
            if not candidates:
                boxes, conf = decode_boxes(out, input_size, radius, size_unit)
            else:
                boxes, conf = decode_box_candidates(out, input_size, radius, n_boxes, box_nms_radius, size_unit)
            # Evaluation crops are not rotated, so the box stays axis-aligned in the image.
            corners = apply_affine(invert_affine(affines)[:, None] if candidates else invert_affine(affines),
                                   boxes.reshape(*boxes.shape[:-1], 2, 2))
            return corners.reshape(boxes.shape), conf

    return jax.jit(predict)


View = tuple[Callable[[Array], Array], Callable[[Array], Array]]


def quarter_turns(n: int) -> list[View]:
    """(turn the images, turn their maps back) for the n-th parts of a full turn (n in 1, 2,
    4): exact on a square crop's heatmap grid."""
    return [(functools.partial(jnp.rot90, k=k, axes=(1, 2)), functools.partial(jnp.rot90, k=-k, axes=(1, 2)))
            for k in (4 * i // n for i in range(n))]


def mirrors(n: int) -> list[View]:
    """The image and its mirror images (n in 1, 2, 4: none; left-right; left-right, up-down and
    both), each its own inverse: exact on a rectangular window's grid."""
    flips = [(), (2,), (1,), (1, 2)][:n]
    return [(lambda x, a=a: jnp.flip(x, a) if a else x,) * 2 for a in flips]


def view_mean(maps_fn: Callable[[Array], Array], images: UInt8[Array, "b h w"], views: list[View]) -> Float[Array, "b ho wo k"]:
    """The mean over ``views`` of ``maps_fn`` of the transformed images, each map transformed
    back; one batch of len(views) x b images."""
    maps = maps_fn(jnp.concatenate([to(images) for to, _ in views]))
    return sum(back(m) for (_, back), m in zip(views, jnp.split(maps, len(views)))) / len(views)


def predict_all(
    task: Task, cfg: Config, variables: dict, indices: np.ndarray, batch_size: int, workers: int,
    ensemble: bool = False, candidates: bool = False, progress: str | None = None,
):
    """(predictions, confidences, valid) for ``indices``, un-augmented, in full-image pixels;
    ``valid`` is False for images that could not be read (their rows are meaningless).
    ``progress``: the label of a progress bar over the batches (None: no bar)."""
    predict = predictor(task, cfg, ensemble, candidates)
    preds, confs, valid = [], [], []
    batches = tqdm(evaluation_batches(task.sample, indices, batch_size, workers), total=-(-len(indices) // batch_size),
                   desc=progress, unit="batch", leave=False, disable=progress is None or not is_writer())
    for chunk, arrays in batches:
        p, c = predict(variables, arrays["image"], arrays["affine"])
        n = len(chunk)  # the rows past it pad the last batch
        preds.append(np.asarray(p)[:n])
        confs.append(np.asarray(c)[:n])
        valid.append(arrays["valid"][:n] > 0)
    return np.concatenate(preds), np.concatenate(confs), np.concatenate(valid)


def choose_boxes(
    ds: PoseDataset, points: np.ndarray, cfg: Config, truth: Truth, variables: dict, indices: np.ndarray,
    candidates: Float[np.ndarray, "n c 4"], ensemble: bool = False, progress: bool = False,
    candidate_confidence: Float[np.ndarray, "n c"] | None = None,
) -> tuple[Float[np.ndarray, "n 4"], Int[np.ndarray, "n"], Float[np.ndarray, "n c"]]:
    """(boxes, choice, scores) of ``indices`` from the detector's ``candidates`` (best first):
    each candidate's score is the landmark net's mean confidence over its landmarks after
    ``detector.box_check_passes`` upright passes from it (the first chain's first margin, then
    re-crops; one view: a check, not the measurement); a candidate replaces candidate 0 where
    it scores ``detector.box_switch_ratio`` times higher (the net sees no satellite on a crop
    of clouds), each score first multiplied by the detector's ``candidate_confidence`` (its
    centre-map peaks, clipped at 0) to the power ``detector.box_confidence_power`` where that
    is not 0. ``boxes`` are the chosen candidate's boxes that its last pass cropped around:
    with one pass the candidate itself, with more the landmarks' box of the pass before, which
    a re-crop has moved from a box beside the satellite onto it. ``progress``: a bar per
    candidate and pass."""
    power = cfg.detector.box_confidence_power
    if power and (candidate_confidence is None or np.shape(candidate_confidence) != candidates.shape[:2]):
        raise JaxposeInputError(
            f"detector.box_confidence_power {power}: the check needs the detector's confidence of each of the "
            f"{candidates.shape[:2]} candidates, got {None if candidate_confidence is None else np.shape(candidate_confidence)}"
        )
    passes = cfg.detector.box_check_passes
    check = dataclasses.replace(cfg, heatmaps=dataclasses.replace(cfg.heatmaps, test_rotations=1, view_voters=False,
                                                                  recrop=passes - 1))
    scores, readable, cropped = [], [], []
    for k in range(candidates.shape[1]):
        boxes = np.array(truth.boxes, dtype=np.float64, copy=True)
        boxes[indices] = candidates[:, k]
        _, conf, valid, last = _predict_chain(ds, points, check, truth, variables, indices, boxes,
                                              check.heatmaps.chain_margins[0], 0.0, ensemble, False,
                                              f"box check {k + 1}/{candidates.shape[1]}" if progress else None)
        scores.append(conf.mean(-1))
        readable.append(valid)
        cropped.append(last)
    scores = np.stack(scores, 1)
    rows = np.arange(len(indices))
    rated = scores * np.clip(candidate_confidence, 0.0, None) ** power if power else scores
    best = rated.argmax(1)
    switch = np.logical_and.reduce(readable) & (rated[rows, best] > cfg.detector.box_switch_ratio * rated[:, 0])
    choice = np.where(switch, best, 0)
    return np.stack(cropped, 1)[rows, choice], choice, scores


def predict_landmarks(
    ds: PoseDataset,
    points: np.ndarray,
    cfg: Config,
    truth: Truth,
    variables: dict,
    indices: np.ndarray,
    boxes: np.ndarray,
    ensemble: bool = False,
    candidates: bool = False,
    progress: bool = False,
):
    """(uv, confidence, valid) of ``indices``. Each chain of passes (one per value of
    ``heatmaps.first_margin``) crops that margin around ``boxes`` (rows of the whole dataset),
    then runs ``heatmaps.recrop`` passes on the boxes of the previous pass's landmarks (crops of
    ``heatmaps.recrop_margin``); all its crops turned by its ``heatmaps.chain_rotation_deg``.
    With ``candidates``, the last pass of each chain gives ``heatmaps.candidates`` points per
    landmark, the chains' side by side (uv (n, k, points_per_landmark, 2), confidence (n, k,
    points_per_landmark); candidate 0 is the first chain's decoder point). Without, one point
    per landmark, which needs a single chain. ``progress``: a bar per pass."""
    chains = cfg.heatmaps.chain_margins
    if not candidates and len(chains) > 1:
        raise JaxposeInputError(
            f"heatmaps.first_margin {list(chains)}: each chain of passes gives its own point per landmark; "
            "predict them as candidates, or give one margin"
        )
    results = [_predict_chain(ds, points, cfg, truth, variables, indices, boxes, first, turn, ensemble, candidates,
                              f"landmarks, chain {c + 1}/{len(chains)}" if progress else None)[:3]
               for c, (first, turn) in enumerate(zip(chains, cfg.heatmaps.chain_rotations))]
    if len(results) == 1:
        return results[0]
    uv, conf = (np.concatenate([r[i] for r in results], axis=2) for i in (0, 1))
    return uv, conf, np.logical_and.reduce([r[2] for r in results])


def predict_voters(
    ds: PoseDataset, points: np.ndarray, cfg: Config, truth: Truth, variables: dict, indices: np.ndarray,
    boxes: np.ndarray, ensemble: bool = False, progress: bool = False,
):
    """The view voters' candidates (``heatmaps.view_voters``): (uv (n, V, k, c, 2), confidence
    (n, V, k, c), valid (n,)) of ``indices``, V = ``heatmaps.test_rotations``, c =
    ``heatmaps.candidates``. Voter v is the first chain of ``predict_landmarks`` with one view,
    every crop turned by the chain's turn plus v full turns / V: each voter re-crops on its
    own landmarks, so its mistakes are its own. ``progress``: a bar per pass."""
    hm = cfg.heatmaps
    one = dataclasses.replace(cfg, heatmaps=dataclasses.replace(hm, test_rotations=1, view_voters=False))
    results = [_predict_chain(ds, points, one, truth, variables, indices, boxes, hm.chain_margins[0], turn, ensemble,
                              True, f"view voter {v + 1}/{len(hm.voter_rotations)}" if progress else None)[:3]
               for v, turn in enumerate(hm.voter_rotations)]
    uv, conf, valid = zip(*results)
    return np.stack(uv, 1), np.stack(conf, 1), np.logical_and.reduce(valid)


def _predict_chain(
    ds: PoseDataset, points: np.ndarray, cfg: Config, truth: Truth, variables: dict, indices: np.ndarray,
    boxes: np.ndarray, first_margin: float, rotation_deg: float, ensemble: bool, candidates: bool,
    progress: str | None,
):
    """One chain of ``predict_landmarks``: its first pass crops ``first_margin``, every pass's
    crops are turned by ``rotation_deg``; ``progress``: the chain's label for a bar per pass.
    (uv, confidence, valid, the boxes of ``indices`` that the last pass cropped around)."""
    boxes = np.array(boxes, dtype=np.float64, copy=True)
    passes = 1 + cfg.heatmaps.recrop
    for p in range(passes):
        if p:
            found = np.asarray(landmark_boxes(jnp.asarray(uv), ds.camera, cfg.landmarks.margin))
            boxes[indices] = np.where(valid[:, None], found, boxes[indices])
        margin = first_margin if p == 0 else cfg.heatmaps.recrop_margin
        task = landmark_task(ds, points, cfg, truth, boxes=boxes, margin=margin, rotation_deg=rotation_deg)
        last = candidates and p == passes - 1
        uv, conf, valid = predict_all(
            task, cfg, variables, indices, cfg.train.batch_size, cfg.train.workers, ensemble, candidates=last,
            progress=progress and f"{progress}, pass {p + 1}/{passes}",
        )
    return uv, conf, valid, boxes[indices]


def landmark_errors(truth: Truth, indices: np.ndarray, uv: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Pixel errors of the landmarks in frame, over the images ``valid`` (default: all)."""
    counted = truth.visible[indices] if valid is None else truth.visible[indices] & valid[:, None]
    err = np.linalg.norm(uv - truth.uv[indices], axis=-1)[counted]
    return {"median_px": float(np.median(err)), "mean_px": float(np.mean(err)), "p90_px": float(np.percentile(err, 90)), "n": int(err.size)}
