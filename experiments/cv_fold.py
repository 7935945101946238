"""The whole pipeline over a cross-validation fold, scored and reported.

    python -m experiments.cv_fold [--config configs/quick.yaml] [--fold 1|all] [--out runs/quick]

With no arguments: the quick CPU config on the synthetic set (generated if missing), fold 1.

Stages, each cached in the run folder (a rerun after a crash or a kill continues from the
stage it reached; training resumes from its last checkpoint):

  data          generate the synthetic SPEED-format set if ``data.root`` does not exist
  landmarks     triangulate the landmark model from ``landmarks.annotations``
  ground_truth  ground-truth 2D landmarks, visibility and boxes of every training image
  detector      train the detector on the other folds; boxes of the held-out fold
  landmark_net  train the landmark HRNet on the other folds; landmarks of the held-out
                fold, from crops around the detector's boxes (checked by the net itself
                with detector.box_candidates > 1); with heatmaps.view_voters, the voters' too
  init          RANSAC PnP on the predicted landmarks
  refine        SA-LMPE over the whole fold in one batched call; with view voters, their own
                RANSAC and SA-LMPE, and the attitude vote (jaxpose.pose.vote)
  score         metrics_scores.json: the paper's Table 1 before and after SA-LMPE
  report        report.md and its figures

With ``train.ensemble: n`` (``detector.train.ensemble``) a stage trains n nets, seeded
train.seed, train.seed + 1, ..., one after the other into ``landmark_net``,
``landmark_net_member1``, ... (``detector``, ...), and predicts with their maps averaged.

``--fold all`` runs every fold into ``<out>/fold<k>`` and aggregates them in ``<out>``.
The last stdout line is the fold's (or the aggregate's) metrics as JSON.

On one host the landmark net trains in a second thread while the detector trains (its
training needs only the ground truth; its predictions wait for the detector's boxes): each
train step leaves part of the cores idle (quick config, 2-core CPU: 40 landmark and 10
detector steps took 1.08-1.41x less time together than one after the other, beside other
jobs). Every net is a function of its own config and seeds either way. An error in one
training is raised once both have stopped. ``--sequential-training`` trains one after the
other.

``--distributed``: one process per host (or GPU), ``--out`` on a shared file system. Every
process trains the two nets, one after the other; process 0 alone runs the other stages and
writes every file, the others wait for it between stages (``--barrier-timeout``).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import json
import logging
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import triangulate as triangulate_cli
from experiments.cli import parse_args, run_and_report
from jaxpose import distributed
from jaxpose.config import Config, add_config_arguments, config_to_dict, load_config
from jaxpose.data import fold_indices, open_training_split
from jaxpose.data.synthetic import SYNTHETIC_LAST_FILE, SYNTHETIC_META, write_dataset
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import project
from jaxpose.io import atomic_write, atomic_write_json, atomic_write_text
from jaxpose.landmarks import landmark_boxes, read_annotations, read_landmarks
from jaxpose.metrics import iou_report, pose_report
from jaxpose.pose import Correspondences, ransac_pnp, salmpe
from jaxpose.pose.box_fit import box_fallback
from jaxpose.pose.ransac import PnPInit
from jaxpose.pose.depth_prior import box_depth_range
from jaxpose.pose.sharded import pad_batch
from jaxpose.pose.vote import attitude_vote
from jaxpose.report import figures, tables
from jaxpose.stages import StageRunner
from jaxpose.train.checkpoint import config_differences, runtime_settings
from jaxpose.train.config import TrainConfig
from jaxpose.train.ensemble import stack_variables
from jaxpose.train.loop import train
from jaxpose.train.state import TrainState
from jaxpose.train.tasks import (
    Truth,
    choose_boxes,
    detector_boxes,
    detector_task,
    ground_truth,
    landmark_errors,
    landmark_task,
    predict_landmarks,
    predict_voters,
)

STAGES = ["data", "landmarks", "ground_truth", "detector", "landmark_net", "init", "refine", "score", "report"]
# What determines each trained model (stored with its checkpoints; a resume under another
# config is refused, naming the field).
DETECTOR_SECTIONS = ("data", "landmarks", "detector")
LANDMARK_SECTIONS = ("data", "landmarks", "model", "heatmaps", "train")
MONTAGE_IMAGES = 8
_log = logging.getLogger("cv_fold")
QUICK_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quick.yaml"



# --- checks before anything runs ------------------------------------------------------------


def check_config(cfg: Config, fold: int) -> None:
    """Errors that must stop the job before any generation or training."""
    if not 1 <= fold <= cfg.data.n_folds:
        raise JaxposeInputError(f"--fold {fold} is out of range 1..{cfg.data.n_folds} (data.n_folds)")


# --- stages -------------------------------------------------------------------------------


def stage_data(cfg: Config, progress: bool) -> dict:
    root = Path(cfg.data.root)
    # A folder without the generator's metadata (real SPEED) is used as it is; a synthetic set
    # is whole once its last file, the annotations, is written, else a kill interrupted it
    # and write_dataset finishes it (the images on disk are kept).
    if root.exists() and (not (root / SYNTHETIC_META).exists() or (root / SYNTHETIC_LAST_FILE).exists()):
        return {"generated": False, "root": str(root)}
    s = cfg.synthetic
    summary = write_dataset(root, n=s.n, seed=s.seed, scale=s.scale, progress=progress)
    return {"generated": True, **summary}


def stage_landmarks(cfg: Config, run_dir: Path) -> dict:
    path = triangulate_cli.annotation_path(cfg)
    if not path.exists():
        raise JaxposeInputError(f"{path}: no landmark annotation file (landmarks.annotations)")
    n = len(read_annotations(path).names)
    if n < 4:
        raise JaxposeInputError(f"{path}: {n} landmarks; PnP needs at least 4")
    return triangulate_cli.run(cfg, run_dir / "landmarks.json")


def stage_ground_truth(ds, points: np.ndarray, cfg: Config, run_dir: Path) -> dict:
    truth = ground_truth(ds, points, cfg.landmarks.margin)
    atomic_write(run_dir / "ground_truth.npz", lambda p: np.savez(p, **dataclasses.asdict(truth)))
    return {"n_images": len(ds), "visible_per_image": float(truth.visible.sum(1).mean())}


def load_truth(run_dir: Path) -> Truth:
    with np.load(run_dir / "ground_truth.npz") as f:
        return Truth(uv=f["uv"], visible=f["visible"], boxes=f["boxes"])


def sections(cfg: Config, names: tuple[str, ...]) -> dict:
    full = config_to_dict(cfg)
    return {k: full[k] for k in names}


@dataclasses.dataclass(frozen=True)
class Trained:
    """The trained nets of one stage: one net, or the members of an ensemble (``ensemble`` in
    its train section), whose outputs the predictions average."""

    states: tuple[TrainState, ...]

    @property
    def ensemble(self) -> bool:
        return len(self.states) > 1

    @functools.cached_property
    def variables(self) -> dict:
        """The net's variables, or the members' stacked on a leading axis (stacked once)."""
        if not self.ensemble:
            return self.states[0].variables
        return stack_variables([s.variables for s in self.states])


def ensemble_member(run: TrainConfig, k: int) -> TrainConfig:
    """The settings of member ``k`` of ``run.ensemble``: a single net's, seeded ``run.seed + k``,
    so that member 0 is the net a run without an ensemble trains, checkpoints included."""
    return dataclasses.replace(run, seed=run.seed + k, ensemble=1)


def member_dir(base: Path, k: int) -> Path:
    return base if k == 0 else base.with_name(f"{base.name}_member{k}")


def train_ensemble(task, run: TrainConfig, train_idx, out: Path, config_of: Callable[[TrainConfig], dict],
                   progress: bool, on_step=None) -> Trained:
    """``run.ensemble`` nets of ``task``, one after the other into ``out``, ``out_member1``, ...,
    each stored with ``config_of(its settings)`` and resumed from its checkpoints."""
    members = [ensemble_member(run, k) for k in range(run.ensemble)]
    return Trained(tuple(train(task, m, train_idx, member_dir(out, k), config=config_of(m), resume=True,
                               progress=progress, on_step=on_step) for k, m in enumerate(members)))


def train_detector(cfg, ds, truth, train_idx, run_dir: Path, progress: bool) -> Trained:
    """The detector's training, or its ensemble's (as ``train_landmark_net``)."""
    def config_of(run: TrainConfig) -> dict:
        return sections(dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, train=run)), DETECTOR_SECTIONS)

    return train_ensemble(detector_task(ds, cfg, truth), cfg.detector.train, train_idx, run_dir / "detector",
                          config_of, progress)


def stage_detector(cfg, ds, truth, train_idx, held, run_dir: Path, progress: bool) -> dict:
    nets = train_detector(cfg, ds, truth, train_idx, run_dir, progress)
    det = cfg.detector
    several = det.n_boxes > 1
    boxes, conf, valid = detector_boxes(ds, cfg, truth, nets.variables, held, nets.ensemble, candidates=several,
                                        progress=progress)
    # boxes / confidence: the top peak's; with detector.box_candidates or test_windows, all
    # of them too (the landmark net chooses among them once trained), with the window
    # (width, height) each came from.
    windows = np.repeat(np.array(det.prediction_windows), det.box_candidates, axis=0)
    arrays = {"boxes": boxes[:, 0], "confidence": conf[:, 0], "candidate_boxes": boxes, "candidate_confidence": conf,
              "candidate_window": windows} if several else {"boxes": boxes, "confidence": conf}
    if distributed.is_writer():
        atomic_write(run_dir / "boxes.npz", lambda p: np.savez(p, valid=valid, **arrays))
    _require_readable(run_dir, valid)
    return {**iou_report(truth.boxes[held][valid], arrays["boxes"][valid]), "skipped_images": int((~valid).sum())}


def train_landmark_net(cfg, ds, points, truth, train_idx, run_dir: Path, progress: bool, on_step=None) -> Trained:
    """The landmark net's training, or its ensemble's (resumed from the checkpoints; returns at
    once if finished)."""
    def config_of(run: TrainConfig) -> dict:
        return sections(dataclasses.replace(cfg, train=run), LANDMARK_SECTIONS)

    return train_ensemble(landmark_task(ds, points, cfg, truth), cfg.train, train_idx, run_dir / "landmark_net",
                          config_of, progress, on_step)


class _Stopped(Exception):
    """The landmark net's training thread was asked to stop."""


class BackgroundTraining:
    """``train(on_step)`` in a thread: `join` returns its result (or raises its error), `stop`
    ends it at its next step (its checkpoints stay, for the resume)."""

    def __init__(self, train_fn: Callable):
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="landmark_net")
        self._future = self._pool.submit(train_fn, self._check)

    def _check(self, step: int) -> None:
        if self._stop.is_set():
            raise _Stopped

    def join(self):
        try:
            return self._future.result()
        except KeyboardInterrupt:
            self._stop.set()  # the thread ends at its next step, which the shutdown waits for
            raise
        finally:
            self._pool.shutdown()

    def stop(self) -> None:
        self._stop.set()
        try:
            self.join()
        except _Stopped:
            pass
        except Exception:  # the error being raised is the caller's; this one is logged
            _log.exception("the landmark net's training failed as well")


def _asked_boxes(windows: np.ndarray, det) -> np.ndarray:
    """Columns of the stored box candidates (from ``windows``, (width, height) each) that the
    config asks for: the first ``box_candidates`` of each of its prediction windows."""
    asked = set(det.prediction_windows)
    seen = collections.Counter()  # boxes of each window so far
    columns = []
    for j, w in enumerate(map(tuple, windows.tolist())):
        if w in asked and seen[w] < det.box_candidates:
            columns.append(j)
        seen[w] += 1
    return np.array(columns)


def _asked_candidates(per_chain: int | None, stored: int, hm) -> np.ndarray:
    """Columns of the stored landmark candidates (``stored`` per landmark, the chains' side by
    side, ``per_chain`` each; None in runs from before it was stored) that the config asks
    for: the first ``heatmaps.candidates`` of each chain. All of them, with a warning, where
    the stored ones cannot give that (other chains, or fewer candidates than asked)."""
    chains = len(hm.chain_margins)
    if per_chain is None or stored != per_chain * chains or hm.candidates > per_chain:
        if per_chain is not None or stored != hm.points_per_landmark:
            _log.warning("heatmaps.candidates and first_margin ask for %d points per landmark; the landmark_net "
                         "stage stored %d: RANSAC uses those (rerun the stage to change them)",
                         hm.points_per_landmark, stored)
        return np.arange(stored)
    return (np.arange(chains)[:, None] * per_chain + np.arange(hm.candidates)).ravel()


def _asked_voter_candidates(stored: int, hm) -> int:
    """How many of each view voter's ``stored`` candidates (one chain) the config asks for: the
    first ``heatmaps.candidates``; all of them, with a warning, where fewer were stored."""
    if hm.candidates > stored:
        _log.warning("heatmaps.candidates asks for %d points per landmark of each view voter; the landmark_net "
                     "stage stored %d: the voters use those (rerun the stage to change them)", hm.candidates, stored)
    return min(hm.candidates, stored)


def stage_landmark_net(cfg, ds, points, truth, train_idx, held, run_dir: Path, progress: bool, trained=None) -> dict:
    """``trained()``: the state of a training that ran beside the detector (waits for it)."""
    with np.load(run_dir / "boxes.npz") as f:
        held_boxes, box_valid = f["boxes"], f["valid"]
        box_candidates = f["candidate_boxes"] if "candidate_boxes" in f else None
        box_confidence = f["candidate_confidence"] if "candidate_confidence" in f else None
        windows = f["candidate_window"] if "candidate_window" in f else None
    nets = trained() if trained is not None else train_landmark_net(cfg, ds, points, truth, train_idx, run_dir, progress)
    checked = {}
    det = cfg.detector  # its box settings are runtime ones: a resumed run may have changed them
    if box_candidates is not None and det.n_boxes > 1:
        if windows is None:  # a run before detector.test_windows: the training window's boxes alone
            windows = np.tile(det.window, (box_candidates.shape[1], 1))
        columns = _asked_boxes(windows, det)
        if len(columns) < det.n_boxes:
            _log.warning("detector.box_candidates and test_windows ask for %d boxes per image; the detector stage "
                         "stored %d of them: checking those", det.n_boxes, len(columns))
        held_boxes, choice, scores = choose_boxes(ds, points, cfg, truth, nets.variables, held,
                                                  box_candidates[:, columns], nets.ensemble, progress=progress,
                                                  candidate_confidence=box_confidence[:, columns])
        checked = {"box_choice": choice, "box_scores": scores}
    elif det.n_boxes > 1:
        _log.warning("detector.box_candidates and test_windows ask for %d boxes per image; the detector stage "
                     "stored its top box alone: no check", det.n_boxes)
    boxes = np.array(truth.boxes, copy=True)
    boxes[held] = np.where(box_valid[:, None], held_boxes, truth.boxes[held])
    candidates = cfg.heatmaps.points_per_landmark > 1
    uv, conf, valid = predict_landmarks(ds, points, cfg, truth, nets.variables, held, boxes, nets.ensemble,
                                        candidates=candidates, progress=progress)
    valid &= box_valid
    # uv / confidence: the decoder's point per landmark; with candidates, all of them too.
    arrays = {"uv": uv[:, :, 0], "confidence": conf[:, :, 0], "candidates_uv": uv, "candidates_confidence": conf,
              "candidates_per_chain": cfg.heatmaps.candidates} if candidates else {"uv": uv, "confidence": conf}
    if cfg.heatmaps.view_voters:
        arrays["voter_uv"], arrays["voter_confidence"], voters_valid = predict_voters(
            ds, points, cfg, truth, nets.variables, held, boxes, nets.ensemble, progress=progress)
        valid &= voters_valid
    # boxes: the held-out images' boxes the first crops were cut from (the checked ones).
    if distributed.is_writer():
        atomic_write(run_dir / "landmarks_pred.npz",
                     lambda p: np.savez(p, valid=valid, boxes=held_boxes, **arrays, **checked))
    return {**_landmark_error(truth, held, arrays["uv"], valid), "skipped_images": int((~valid).sum()),
            **({"boxes_switched": int((checked["box_choice"] > 0).sum())} if checked else {})}


def _landmark_error(truth: Truth, held: np.ndarray, uv: np.ndarray, valid: np.ndarray) -> dict:
    """The held-out landmark error under the names of metrics.json."""
    err = landmark_errors(truth, held, uv, valid)
    return {"err_px_mean": err["mean_px"], "err_px_median": err["median_px"]}


def initial_poses(cfg: Config, camera, points: np.ndarray, uv: np.ndarray, conf: np.ndarray, boxes: np.ndarray):
    """(RANSAC's PnPInit, the chosen points' confidences (B, N), the depth range (B, 2)):
    RANSAC on the landmarks, (B, N, 2), or their candidates, (B, N, C, 2), within the depth
    range that the detector's boxes imply for the landmark model."""
    depth = box_depth_range(boxes, points, camera.K, cfg.landmarks.margin, cfg.pose.ransac_depth_slack,
                            image_size=(camera.width, camera.height))
    init = ransac_pnp(uv, points, camera.K, camera.dist, conf, cfg.pose, depth_range=depth)
    chosen_conf = np.take_along_axis(conf, init.choice[..., None], axis=-1)[..., 0] if uv.ndim == 4 else conf
    return init, chosen_conf, depth


def crop_boxes(run_dir: Path) -> np.ndarray:
    """The held-out boxes the landmarks' first crops were cut from (the checked ones); in runs
    from before they were stored, the detector's top boxes."""
    with np.load(run_dir / "landmarks_pred.npz") as f:
        if "boxes" in f:
            return f["boxes"]
    with np.load(run_dir / "boxes.npz") as f:
        return f["boxes"]


def stage_init(cfg, ds, points, run_dir: Path) -> dict:
    with np.load(run_dir / "landmarks_pred.npz") as f:
        uv, conf = f["uv"], f["confidence"]
        if "candidates_uv" in f:
            # heatmaps.candidates is a runtime setting: a rerun of this stage may ask for fewer.
            per_chain = int(f["candidates_per_chain"]) if "candidates_per_chain" in f else None
            columns = _asked_candidates(per_chain, f["candidates_uv"].shape[2], cfg.heatmaps)
            if len(columns) > 1:
                uv, conf = f["candidates_uv"][:, :, columns], f["candidates_confidence"][:, :, columns]
    boxes = crop_boxes(run_dir)
    init, chosen_conf, depth = initial_poses(cfg, ds.camera, points, uv, conf, boxes)
    atomic_write(run_dir / "init.npz", lambda p: np.savez(
        p, q=init.q, t=init.t, valid=init.valid, stage=init.stage, inliers=init.inliers, choice=init.choice,
        points2d=init.points2d, confidence=chosen_conf, depth_range=depth,
    ))
    return {"valid_rate": float(init.valid.mean())}


REFINE_BATCH_MULTIPLE = 8


def refined_poses(cfg: Config, camera, points: np.ndarray, init: PnPInit, conf: np.ndarray, depth: np.ndarray,
                  uv: np.ndarray) -> dict[str, np.ndarray]:
    """SA-LMPE's result as arrays, with ``box_fitted``, ``points2d``, ``refined_from`` and
    ``start_q`` / ``start_t``: SA-LMPE on the landmarks RANSAC chose (one candidate each,
    ``points2d``; pose.refine_from_inliers: its consensus set, ``refined_from`` (B, N) the
    points SA-LMPE saw) with their confidences ``conf``, from its pose (``start_*``), within
    the depths ``depth`` the boxes allow; then the invalid poses whose translation
    pose.box_fallback_iou takes from the box of the landmarks ``uv`` (the decoder's point per
    landmark, (B, N, 2))."""
    seen = init.refinement_points(cfg.pose)
    corr = Correspondences.create(seen, points, camera, init.q, init.t, conf, depth)
    # Padded (copies of the last image; each image is refined as if alone): held-out folds a
    # few unreadable images apart, and predict_test's split, then share one compilation.
    padded = salmpe(pad_batch(corr, REFINE_BATCH_MULTIPLE), config=cfg.pose)
    out = {k: np.asarray(v)[: corr.batch] for k, v in padded._asdict().items()} | {
        "points2d": init.points2d, "refined_from": np.all(np.isfinite(seen), -1), "start_q": init.q, "start_t": init.t}
    out["t"], out["box_fitted"] = box_fallback(out["q"], out["t"], out["valid"], points, uv, camera,
                                               cfg.landmarks.margin, cfg.pose.box_fallback_iou)
    return out


def voted_poses(cfg: Config, camera, points: np.ndarray, pooled: dict[str, np.ndarray], voter_uv: np.ndarray,
                voter_conf: np.ndarray, boxes: np.ndarray) -> dict[str, np.ndarray]:
    """``pooled`` (refined_poses' result) where it wins the attitude vote, else the winning
    view voter's pose (heatmaps.view_voters): each voter's candidates, (B, V, N, C, 2) and
    (B, V, N, C), get RANSAC within the depth range of ``boxes`` and SA-LMPE as the pooled
    ones did; each pose weighs its SA-LMPE inliers, the pooled one all N landmarks
    (jaxpose.pose.vote). Every array is the chosen pose's; ``vote_choice`` (B,) is 0 for the
    pooled pose and v + 1 for voter v, ``vote_q`` (B, 1 + V, 4) and ``vote_weight`` (B, 1 + V)
    what the vote saw."""
    poses = [pooled]
    for v in range(voter_uv.shape[1]):
        init, conf, depth = initial_poses(cfg, camera, points, voter_uv[:, v], voter_conf[:, v], boxes)
        poses.append(refined_poses(cfg, camera, points, init, conf, depth, voter_uv[:, v, :, 0]))
    q = np.stack([p["q"] for p in poses], 1)
    weight = np.stack([np.full(len(q), float(len(points)))] + [p["inliers"].sum(1).astype(float) for p in poses[1:]], 1)
    choice = np.asarray(attitude_vote(jnp.asarray(q), jnp.asarray(weight), cfg.pose.vote_tol_rad))
    rows = np.arange(len(q))
    out = {k: np.stack([p[k] for p in poses], 1)[rows, choice] for k in pooled}
    return {**out, "vote_choice": choice, "vote_q": q, "vote_weight": weight}


def stage_refine(cfg, ds, points, run_dir: Path) -> dict:
    with np.load(run_dir / "init.npz") as f:
        init, conf, depth = PnPInit(**{k: f[k] for k in PnPInit._fields}), f["confidence"], f["depth_range"]
    with np.load(run_dir / "landmarks_pred.npz") as f:
        uv = f["uv"]
        # The setting decides, not the file: a resume with view_voters off after a stage that stored them does not vote.
        voters = (f["voter_uv"], f["voter_confidence"]) if "voter_uv" in f and cfg.heatmaps.view_voters else None
        if voters is not None:  # as the pooled ones (stage_init)
            k = _asked_voter_candidates(voters[0].shape[3], cfg.heatmaps)
            voters = (voters[0][:, :, :, :k], voters[1][:, :, :, :k])
    if cfg.heatmaps.view_voters and voters is None:
        _log.warning("heatmaps.view_voters: the landmark_net stage stored no voters' landmarks; no vote")
    t_start = time.perf_counter()
    out = refined_poses(cfg, ds.camera, points, init, conf, depth, uv)
    if voters is not None:
        out = voted_poses(cfg, ds.camera, points, out, *voters, crop_boxes(run_dir))
    seconds = time.perf_counter() - t_start
    atomic_write(run_dir / "refined.npz", lambda p: np.savez(p, **out))
    return {"seconds_with_compile": seconds, "valid_rate": float(out["valid"].mean()),
            "lm_converged_rate": float(out["lm_converged"].mean()), "box_fitted": int(out["box_fitted"].sum()),
            **({"voted": int((out["vote_choice"] > 0).sum())} if voters is not None else {})}


def _reprojection_errors(uv, points, q, t, camera) -> np.ndarray:
    X = jnp.broadcast_to(jnp.asarray(points), (len(q),) + points.shape)
    return np.linalg.norm(uv - np.asarray(project(jnp.asarray(q), jnp.asarray(t), X, camera)), axis=-1)


def _require_readable(run_dir: Path, valid: np.ndarray) -> None:
    """A fold's scores need at least one readable held-out image (``valid``)."""
    if not valid.any():
        raise JaxposeInputError(f"{run_dir}: none of its {len(valid)} held-out images was readable; nothing to score")


def chosen_points(ref, init) -> np.ndarray:
    """Each refined pose's own points, (B, N, 2): the RANSAC choice it was refined from (a
    view voter's where the vote took its pose; the pooled RANSAC's in runs from before
    refined.npz stored them)."""
    return ref["points2d"] if "points2d" in ref else init["points2d"]


def fold_metrics(fold: int, run_dir: Path, truth: Truth, held: np.ndarray, ds, margin: float) -> dict:
    """metrics.json's scores of a fold, from the arrays its stages wrote in ``run_dir``."""
    box = np.load(run_dir / "boxes.npz")
    lmp = np.load(run_dir / "landmarks_pred.npz")
    init = np.load(run_dir / "init.npz")
    ref = np.load(run_dir / "refined.npz")
    valid = lmp["valid"]
    _require_readable(run_dir, valid)
    points2d = chosen_points(ref, init)
    q_gt, t_gt = ds.q[held][valid], ds.t[held][valid]
    return {
        "fold": fold,
        "n_images": int(valid.sum()),
        "skipped_images": int((~valid).sum()),
        "detection": iou_report(truth.boxes[held][valid], box["boxes"][valid]),
        # The boxes the first crops used: the detector's after the landmark net's check
        # (detector.box_candidates > 1; absent without it), re-cropped on its landmarks with
        # detector.box_check_passes > 1.
        **({"detection_checked": iou_report(truth.boxes[held][valid], lmp["boxes"][valid]),
            "boxes_switched": int((lmp["box_choice"] > 0).sum())} if "box_choice" in lmp else {}),
        # The second stage's box: the ground truth's box rule on the last pass's landmarks
        # (heatmaps.recrop passes, each cropped on the previous one's box).
        "detection_refined": iou_report(truth.boxes[held][valid], np.asarray(landmark_boxes(jnp.asarray(lmp["uv"]), ds.camera, margin))[valid]),
        "landmarks": _landmark_error(truth, held, lmp["uv"], valid),
        # The points SA-LMPE refines: one candidate per landmark, chosen by RANSAC.
        "landmarks_chosen": _landmark_error(truth, held, points2d, valid),
        "init": pose_report(q_gt, t_gt, init["q"][valid], init["t"][valid]),
        "refined": pose_report(q_gt, t_gt, ref["q"][valid], ref["t"][valid]),
        # The paper's count: points SA-LMPE itself removed of those it refined from (absent in
        # runs from before refined.npz stored them) ...
        **({"outliers_per_image": outliers_per_image(ref["refined_from"], ref["inliers"], valid)}
           if "refined_from" in ref else {}),
        # ... and every usable point the final pose leaves out: with pose.refine_from_inliers,
        # RANSAC's outliers too.
        "excluded_per_image": outliers_per_image(np.all(np.isfinite(points2d), -1), ref["inliers"], valid),
        # Invalid poses are scored as they are (the challenge scores every image): counted here.
        "invalid_poses": int((~ref["valid"][valid]).sum()),
        # Of those, the ones whose translation pose.box_fallback_iou fitted to the landmarks' box
        # (0 in runs from before it).
        "box_fitted": int(ref["box_fitted"][valid].sum()) if "box_fitted" in ref else 0,
        # Whether "refined" is the attitude vote's pose (heatmaps.view_voters), and how many
        # poses a view voter's replaced there (0 without the vote).
        "vote": "vote_choice" in ref,
        "voted": int((ref["vote_choice"][valid] > 0).sum()) if "vote_choice" in ref else 0,
        "lm_converged_rate": float(ref["lm_converged"][valid].mean()),
        "init_valid_rate": float(init["valid"][valid].mean()),
    }


def outliers_per_image(used: np.ndarray, inliers: np.ndarray, valid: np.ndarray) -> float:
    """Points of ``used`` (B, N) outside ``inliers`` (B, N), per readable image (``valid``)."""
    return float((np.asarray(used) & ~np.asarray(inliers))[valid].sum(1).mean())


def stage_score(fold, run_dir, truth, held, ds, margin: float) -> dict:
    metrics = fold_metrics(fold, run_dir, truth, held, ds, margin)
    atomic_write_json(run_dir / "metrics_scores.json", metrics)
    return {"S_init": metrics["init"]["S"], "S": metrics["refined"]["S"]}


def stage_report(run_dir, truth, held, ds, points, rng_seed: int = 0) -> dict:
    metrics = json.loads((run_dir / "metrics_scores.json").read_text())
    lmp, init, ref = (np.load(run_dir / f) for f in ("landmarks_pred.npz", "init.npz", "refined.npz"))
    boxes = crop_boxes(run_dir)
    valid = lmp["valid"]
    fig_dir = run_dir / "figures"
    pick = np.random.default_rng(rng_seed).choice(np.flatnonzero(valid), min(MONTAGE_IMAGES, int(valid.sum())), replace=False)
    uv_refined = np.asarray(project(jnp.asarray(ref["q"][pick]), jnp.asarray(ref["t"][pick]),
                                    jnp.broadcast_to(jnp.asarray(points), (len(pick),) + points.shape), ds.camera))
    det_tiles, pose_tiles = [], []
    for k, j in enumerate(pick):
        image = ds.load_image(int(held[j]))
        det_tiles.append(figures.draw_detection(image, boxes[j], lmp["uv"][j], truth.boxes[held[j]], truth.uv[held[j]]))
        pose_tiles.append(figures.draw_wireframe(image, uv_refined[k]))
    figures.write_png(fig_dir / "detections.png", figures.montage(det_tiles))
    figures.write_png(fig_dir / "poses.png", figures.montage(pose_tiles))
    figures.error_histograms(
        {
            "RANSAC init": _reprojection_errors(init["points2d"][valid], points, init["q"][valid], init["t"][valid], ds.camera),
            "SA-LMPE": _reprojection_errors(chosen_points(ref, init)[valid], points, ref["q"][valid], ref["t"][valid], ds.camera),
        },
        fig_dir / "reprojection_errors.png",
    )
    q_gt, t_gt = ds.q[held][valid], ds.t[held][valid]
    # Each pose's own start: a view voter's RANSAC pose where the vote took its refinement.
    start = (ref["start_q"], ref["start_t"]) if "start_q" in ref else (init["q"], init["t"])
    rounds = [pose_report(q_gt, t_gt, start[0][valid], start[1][valid])]
    rounds += [pose_report(q_gt, t_gt, ref["round_q"][valid, r], ref["round_t"][valid, r]) for r in range(ref["round_q"].shape[1])]
    returned = pose_report(q_gt, t_gt, ref["q"][valid], ref["t"][valid])
    keys = ("S_R", "S_T", "S")
    metrics["scores_over_rounds"] = {k: [r[k] for r in rounds] for k in keys}
    figures.scores_over_rounds(metrics["scores_over_rounds"], fig_dir / "scores_over_rounds.png",
                               final={k: returned[k] for k in keys})
    return metrics


def write_report(run_dir: Path, metrics: dict, title: str) -> None:
    figs = "\n\n".join(
        f"![{name}](figures/{name}.png)" for name in ("detections", "poses", "reprojection_errors", "scores_over_rounds")
        if (run_dir / "figures" / f"{name}.png").exists()
    )
    text = "\n\n".join(
        [
            f"# {title}",
            f"{metrics['n_images']} held-out images ({metrics.get('skipped_images', 0)} unreadable, skipped); "
            f"{metrics['invalid_poses']} refined poses are flagged invalid (pose.valid_* settings) and scored as "
            "they are: like the challenge, every image counts in the mean"
            + (f"; {metrics['box_fitted']} of them have their translation fitted to the landmarks' box "
               "(pose.box_fallback_iou)." if metrics.get("box_fitted") else ".")
            + (f" The attitude vote of the view voters replaced {metrics['voted']} pooled poses "
               "(heatmaps.view_voters)." if metrics.get("voted") else ""),
            tables.table1(metrics),
            tables.box_line(metrics),
            tables.landmark_line(metrics),
            *(["## Per fold", "The pooled means above are over every fold's images; its medians are the folds' "
               "medians averaged.", tables.per_fold_table(metrics["per_fold"])] if "per_fold" in metrics else []),
            *(["## Figures", figs] if figs else []),
            "## Time per stage",
            tables.timings_table(metrics["timings_s"]),
        ]
    )
    atomic_write_text(run_dir / "report.md", text + "\n")


# --- one fold, all folds ----------------------------------------------------------------------


def run_fold(cfg: Config, fold: int, run_dir: Path, progress: bool = True, together: bool = True,
             label: str = "") -> dict:
    """One fold's stages (module docstring); ``together``: the landmark net trains beside the
    detector on a single host; ``label`` starts each stage's line (--fold all: which fold)."""
    check_config(cfg, fold)
    cfg = dataclasses.replace(
        cfg,
        train=dataclasses.replace(cfg.train, fold=fold),
        detector=dataclasses.replace(cfg.detector, train=dataclasses.replace(cfg.detector.train, fold=fold)),
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = distributed.is_writer()
    if writer:
        _check_run_config(cfg, run_dir)
    say = print if writer else _log.info
    # Each stage records the runtime settings it ran with: config.json holds the latest run's.
    runner = StageRunner(run_dir, STAGES, echo=lambda line: say(label + line), writer=writer, sync=distributed.barrier,
                         settings=runtime_settings(json.loads(json.dumps(config_to_dict(cfg)))))
    runner.run("data", lambda: stage_data(cfg, progress))
    ds = open_training_split(cfg.data)
    train_idx, held = fold_indices(len(ds), fold, cfg.data.n_folds)
    runner.run("landmarks", lambda: stage_landmarks(cfg, run_dir))
    points = np.asarray(read_landmarks(run_dir / "landmarks.json").points)
    runner.run("ground_truth", lambda: stage_ground_truth(ds, points, cfg, run_dir))
    truth = load_truth(run_dir)
    # The landmark net trains beside the detector (module docstring): the detector stage's time
    # is then both trainings' overlap, the landmark_net stage's the rest of its own and its
    # predictions.
    beside = None
    if together and jax.process_count() == 1 and not runner.done("detector") and not runner.done("landmark_net"):
        beside = BackgroundTraining(
            lambda on_step: train_landmark_net(cfg, ds, points, truth, train_idx, run_dir, progress, on_step)
        )
    try:
        runner.run("detector", lambda: stage_detector(cfg, ds, truth, train_idx, held, run_dir, progress), everywhere=True)
    except BaseException:
        if beside is not None:
            beside.stop()
        raise
    runner.run(
        "landmark_net",
        lambda: stage_landmark_net(cfg, ds, points, truth, train_idx, held, run_dir, progress,
                                   trained=beside.join if beside is not None else None),
        everywhere=True,
    )
    runner.run("init", lambda: stage_init(cfg, ds, points, run_dir))
    runner.run("refine", lambda: stage_refine(cfg, ds, points, run_dir))
    runner.run("score", lambda: stage_score(fold, run_dir, truth, held, ds, cfg.landmarks.margin))
    metrics = runner.run("report", lambda: stage_report(run_dir, truth, held, ds, points))
    metrics["timings_s"] = runner.timings()
    if writer:
        write_report(run_dir, metrics, f"jaxpose cross-validation, fold {fold}")
        atomic_write_json(run_dir / "metrics.json", metrics)
    return metrics


def _check_run_config(cfg: Config, run_dir: Path) -> None:
    """A run folder belongs to one config: continuing it under another is refused. Runtime
    settings (jaxpose.train.config.RUNTIME_FIELDS) may change; config.json then records the
    new ones, which the stages still to run use (stages.json records each stage's)."""
    path = run_dir / "config.json"
    current = json.loads(json.dumps(config_to_dict(cfg)))
    if not path.exists():
        atomic_write_json(path, current)
        return
    saved = json.loads(path.read_text())
    diff = config_differences(saved, current)
    if diff:
        raise JaxposeInputError(f"{run_dir} was run with another config ({', '.join(diff)}); use another --out")
    if saved != current:
        _log.info("%s: runtime settings changed since its first run; config.json now records this run's "
                  "(stages.json, the ones each stage ran with)", path)
        atomic_write_json(path, current)


def run_all(cfg: Config, run_dir: Path, progress: bool = True, together: bool = True) -> dict:
    per_fold = []
    for f in range(1, cfg.data.n_folds + 1):
        label = f"fold {f}/{cfg.data.n_folds} "
        per_fold.append(run_fold(cfg, f, run_dir / f"fold{f}", progress, together, label=label))
        if distributed.is_writer():
            m = per_fold[-1]
            print(f"{label}done: mean S {m['init']['S']:.4f} (RANSAC) -> {m['refined']['S']:.4f} (refined), "
                  f"{m['n_images']} images, {sum(m['timings_s'].values()) / 60:.1f} min of stages")
    n = np.array([m["n_images"] for m in per_fold], float)

    def pooled(section: str, key: str):
        vals = np.array([m[section][key] for m in per_fold], float)
        return (n[:, None] * vals if vals.ndim == 2 else n * vals).sum(0) / n.sum()

    agg = {
        "folds": len(per_fold),
        "n_images": int(n.sum()),
        "per_fold": per_fold,
        # Means pool the folds' images; medians are the folds' medians averaged.
        **{
            sec: {k: (int(n.sum()) if k == "n_images" else
                      pooled(sec, k).tolist() if isinstance(v, list) else float(pooled(sec, k)))
                  for k, v in per_fold[0][sec].items() if isinstance(v, (int, float, list))}
            for sec in ("detection", "detection_checked", "detection_refined", "landmarks", "landmarks_chosen", "init", "refined")
            if all(sec in m for m in per_fold)  # detection_checked: only with the box check
        },
        **({"boxes_switched": int(sum(m["boxes_switched"] for m in per_fold))}
           if all("boxes_switched" in m for m in per_fold) else {}),
        **{k: float((n * [m[k] for m in per_fold]).sum() / n.sum())
           for k in ("outliers_per_image", "excluded_per_image", "lm_converged_rate", "init_valid_rate")
           if all(k in m for m in per_fold)},
        "skipped_images": int(sum(m.get("skipped_images", 0) for m in per_fold)),
        "invalid_poses": int(sum(m["invalid_poses"] for m in per_fold)),
        "box_fitted": int(sum(m.get("box_fitted", 0) for m in per_fold)),
        "vote": any(m.get("vote", False) for m in per_fold),
        "voted": int(sum(m.get("voted", 0) for m in per_fold)),
        "timings_s": {k: float(sum(m["timings_s"][k] for m in per_fold)) for k in per_fold[0]["timings_s"]},
    }
    if distributed.is_writer():
        write_report(run_dir, agg, f"jaxpose {len(per_fold)}-fold cross-validation")
        atomic_write_json(run_dir / "metrics.json", agg)
    return agg


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(parser, default=str(QUICK_CONFIG))
    parser.add_argument("--fold", default="1", help="held-out fold, 1..data.n_folds, or 'all'")
    parser.add_argument("--out", default="runs/quick", help="run folder")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.add_argument(
        "--sequential-training", action="store_true",
        help="train the landmark net after the detector, not beside it (the same nets; slower)",
    )
    distributed.add_arguments(parser)
    args = parse_args(parser, argv)
    jax.config.update("jax_enable_x64", True)

    def job() -> dict:
        distributed.initialize(args)
        cfg = load_config(args.config, args.overrides)
        if args.fold == "all":
            return run_all(cfg, Path(args.out), not args.no_progress, not args.sequential_training)
        try:
            fold = int(args.fold)
        except ValueError:
            raise JaxposeInputError(f"--fold {args.fold!r}: expected a fold number or 'all'") from None
        return run_fold(cfg, fold, Path(args.out), not args.no_progress, not args.sequential_training)

    return run_and_report(job)


if __name__ == "__main__":
    sys.exit(main())
