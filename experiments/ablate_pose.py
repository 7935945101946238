"""Differentiable-pose ablations on a finished cv_fold run (issue 6).

    python -m experiments.ablate_pose --run runs/quick [--set finetune_steps=150 ...] [--parts decoders,...]

Parts, each scored on the run's held-out fold and cached in ``<run>/ablation.json`` (a rerun
skips the finished parts, and the finished fine-tuning variants; a part computed under
other settings is redone):

  decoders     argmax + quarter shift, DARK, soft-argmax (global, windowed): landmark error
               and S of each, from the run's landmark net and detector boxes
  refinement   RANSAC only; LMPE with a fixed delta; SA-LMPE without / with the confidence
               gate and / or confidence weights; the paper's schedule against one tuned by
               gradient descent (training-fold images, smooth outlier mask, unrolled)
  finetune     the landmark net fine-tuned for the same number of extra steps with the
               heatmap loss, the pose loss (S of SA-LMPE's pose, through the soft-argmax and
               the implicit adjoint), and both
  sensitivity  each landmark's influence ||d pose / d z_i|| over the fold (bar plot); the
               covariance-predicted pose error against the actual error (calibration plot)

Writes ``ablation.json``, ``ablation.md`` (linked from ``report.md``) and PNG figures in
``figures/``. The settings are ``jaxpose.config.AblationConfig`` (``--config`` YAML of its
fields, ``--set field=value``). The last stdout line is a JSON summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cv_fold, predict_test
from experiments.cli import parse_args, run_and_report
from jaxpose.config import AblationConfig, Config, add_config_arguments, config_to_dict, load_config
from jaxpose.data import fold_indices, open_training_split
from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write_json, atomic_write_text, read_json
from jaxpose.landmarks import read_landmarks
from jaxpose.metrics import pose_report, rotation_error_deg, translation_error
from jaxpose.pose import Correspondences, ransac_pnp, salmpe
from jaxpose.pose.sensitivity import landmark_influence
from jaxpose.pose.tuning import schedule_of, tune_schedule
from jaxpose.report import figures
from jaxpose.train.pose_loss import finetune, with_pose
from jaxpose.train.tasks import detector_boxes, landmark_errors, landmark_task, predict_landmarks

PARTS = ("decoders", "refinement", "finetune", "sensitivity")
DECODERS = ("argmax_quarter", "dark", "soft_argmax", "soft_argmax_window")
DIFFERENTIABLE = ("soft_argmax", "soft_argmax_window")
# What each part's result depends on (besides the run): a change redoes the part.
PART_SETTINGS = {
    "decoders": (),
    "refinement": ("tune_images", "tune_steps", "tune_lr", "mask_softness_px", "lmpe_delta", "seed"),
    "finetune": ("finetune_steps", "finetune_lr", "batch_size", "mix_pose_weight", "seed"),
    "sensitivity": (),
}
FINETUNE_VARIANTS = {"heatmap": (1.0, 0.0), "pose": (0.0, 1.0), "mixed": (1.0, None)}  # None: mix_pose_weight
REQUIRED = ("config.json", "stages.json", "landmarks.json", "ground_truth.npz", "boxes.npz",
            "landmarks_pred.npz", "init.npz", "refined.npz")
REPORT_MARK = "## Pose ablations"

log = logging.getLogger("ablate_pose")


# --- the run --------------------------------------------------------------------------------


@dataclasses.dataclass
class Run:
    dir: Path
    cfg: Config
    ds: object
    points: np.ndarray
    truth: object
    train_idx: np.ndarray
    held: np.ndarray
    box_valid: np.ndarray
    held_boxes: np.ndarray
    _nets: tuple | None = None

    def nets(self) -> tuple[dict, dict]:
        """(detector, landmark net) variables, restored once. Their checkpoints must be there:
        restoring goes through the training loop, which would otherwise train afresh."""
        if self._nets is None:
            ensembles = {k: v for k, v in (("train.ensemble", self.cfg.train.ensemble),
                                            ("detector.train.ensemble", self.cfg.detector.train.ensemble)) if v > 1}
            if ensembles:
                raise JaxposeInputError(
                    f"{self.dir}: the ablations study one detector and one landmark net; this run trains ensembles ("
                    + ", ".join(f"{k} = {v}" for k, v in ensembles.items()) + ")")
            for name, epochs in (("detector", self.cfg.detector.train.epochs), ("landmark_net", self.cfg.train.epochs)):
                ckpt = self.dir / name / "checkpoints"
                if epochs > 0 and not (ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())):
                    raise JaxposeInputError(f"{ckpt}: no checkpoint of the trained {name}")
            self._nets = tuple(n.variables for n in predict_test.trained_nets(self.cfg, self.dir, self.ds, self.points))
        return self._nets

    def landmarks(self, cfg: Config, variables: dict, indices: np.ndarray, boxes: np.ndarray):
        """(uv, confidence, valid) of ``indices`` from crops around ``boxes`` (one per index),
        as cv_fold predicts them (with its ``heatmaps.recrop`` passes); one point per landmark,
        so with several chains of passes (``heatmaps.first_margin`` a list) only the first's."""
        all_boxes = np.array(self.truth.boxes, copy=True)
        all_boxes[indices] = boxes
        hm = cfg.heatmaps
        first = dataclasses.replace(hm, first_margin=hm.chain_margins[0], chain_rotation_deg=hm.chain_rotations[:1])
        return predict_landmarks(self.ds, self.points, dataclasses.replace(cfg, heatmaps=first), self.truth, variables,
                                 indices, all_boxes)


def open_run(run_dir: Path) -> Run:
    """The finished cv_fold run in ``run_dir``; a missing file is an error naming it."""
    for name in REQUIRED:
        if not (run_dir / name).exists():
            raise JaxposeInputError(f"{run_dir / name}: missing; ablate_pose needs a finished cv_fold run (the refine stage)")
    stages = read_json(run_dir / "stages.json", "stage record")
    for stage in ("detector", "landmark_net", "refine"):
        if stage not in stages:
            raise JaxposeInputError(f"{run_dir / 'stages.json'}: the {stage} stage has not finished; run cv_fold first")
    cfg = predict_test.fold_config(run_dir)
    ds = open_training_split(cfg.data)
    train_idx, held = fold_indices(len(ds), cfg.train.fold, cfg.data.n_folds)
    with np.load(run_dir / "boxes.npz") as f:
        held_boxes, box_valid = f["boxes"], f["valid"]
    with np.load(run_dir / "landmarks_pred.npz") as f:
        # The boxes the run's landmarks were cropped from (after the landmark net's check of
        # the detector's candidates, detector.box_candidates and box_check_passes), where the
        # run stored them.
        held_boxes = f["boxes"] if "boxes" in f else held_boxes
    return Run(run_dir, cfg, ds, np.asarray(read_landmarks(run_dir / "landmarks.json").points),
               cv_fold.load_truth(run_dir), train_idx, held, box_valid, held_boxes)


def _npz(run: Run, name: str) -> dict:
    with np.load(run.dir / name) as f:
        return dict(f)


# --- scoring ----------------------------------------------------------------------------------


SUMMARY_KEYS = ("S", "S_R", "S_T", "S_median", "E_R_deg_median", "E_T_m_median")


def _summary(report: dict) -> dict:
    return {k: report[k] for k in SUMMARY_KEYS}


def score_poses(run: Run, q: np.ndarray, t: np.ndarray, valid: np.ndarray) -> dict:
    return _summary(pose_report(run.ds.q[run.held][valid], run.ds.t[run.held][valid], q[valid], t[valid]))


def evaluate(run: Run, uv, conf, valid, pose_cfg=None, schedule=None) -> dict:
    """Landmark error, RANSAC and SA-LMPE scores of held-out landmarks."""
    pose_cfg = pose_cfg or run.cfg.pose
    init = ransac_pnp(uv, run.points, run.ds.camera.K, run.ds.camera.dist, conf, pose_cfg)
    seen = init.refinement_points(pose_cfg)
    corr = Correspondences.create(seen, run.points, run.ds.camera, init.q, init.t, conf)
    res = salmpe(corr, schedule, config=pose_cfg)
    err = landmark_errors(run.truth, run.held, uv, valid)
    return {
        "landmark_px_mean": err["mean_px"],
        "landmark_px_median": err["median_px"],
        "init": score_poses(run, init.q, init.t, valid),
        "refined": score_poses(run, np.asarray(res.q), np.asarray(res.t), valid),
        "outliers_per_image": cv_fold.outliers_per_image(np.all(np.isfinite(seen), -1), res.inliers, valid),
    }


def predict_held(run: Run, variables: dict, decoder: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Held-out landmarks from the run's boxes (``open_run``), decoded with ``decoder``."""
    cfg = dataclasses.replace(run.cfg, heatmaps=dataclasses.replace(run.cfg.heatmaps, decoder=decoder))
    boxes = np.where(run.box_valid[:, None], run.held_boxes, run.truth.boxes[run.held])
    uv, conf, ok = run.landmarks(cfg, variables, run.held, boxes)
    return uv, conf, ok & run.box_valid


def pose_loss_decoder(cfg: Config) -> str:
    """The run's decoder if it has a gradient, else the windowed soft-argmax."""
    return cfg.heatmaps.decoder if cfg.heatmaps.decoder in DIFFERENTIABLE else "soft_argmax_window"


# --- parts ------------------------------------------------------------------------------------


def part_decoders(run: Run, settings: AblationConfig, progress: bool) -> dict:
    _, lm = run.nets()
    return {name: evaluate(run, *predict_held(run, lm, name)) for name in DECODERS}


def _tuning_images(run: Run, settings: AblationConfig) -> dict:
    """Training-fold images (the nets saw them: their landmarks are better than held-out
    ones) with the detector's boxes, the landmark net's predictions and RANSAC poses."""
    rng = np.random.default_rng(settings.seed)
    idx = np.sort(rng.choice(run.train_idx, min(settings.tune_images, len(run.train_idx)), replace=False))
    det, lm = run.nets()
    cfg = run.cfg
    boxes, _, box_ok = detector_boxes(run.ds, cfg, run.truth, det, idx)
    uv, conf, ok = run.landmarks(cfg, lm, idx, boxes)
    keep = ok & box_ok
    idx, uv, conf = idx[keep], uv[keep], conf[keep]
    if len(idx) < 1:
        raise JaxposeInputError(f"{run.dir}: none of the {len(keep)} tuning images could be read")
    init = ransac_pnp(uv, run.points, run.ds.camera.K, run.ds.camera.dist, conf, cfg.pose)
    return {"idx": idx, "corr": Correspondences.create(init.refinement_points(cfg.pose), run.points, run.ds.camera,
                                                       init.q, init.t, conf)}


def part_refinement(run: Run, settings: AblationConfig, progress: bool) -> dict:
    lmp, init = _npz(run, "landmarks_pred.npz"), _npz(run, "init.npz")
    uv, conf, valid = lmp["uv"], lmp["confidence"], lmp["valid"]
    base = run.cfg.pose
    d = settings.lmpe_delta
    no_removal = 1e9  # px: no residual exceeds it
    variants = {
        "LMPE, fixed delta": dataclasses.replace(base, delta0=d, delta_min=d, lambda_delta=1.0, eps0=no_removal,
                                                 eps_min=no_removal, confidence_gate=False),
        "SA-LMPE": dataclasses.replace(base, confidence_gate=False, confidence_weighting=False),
        "SA-LMPE + confidence gate": dataclasses.replace(base, confidence_gate=True, confidence_weighting=False),
        "SA-LMPE + confidence weights": dataclasses.replace(base, confidence_gate=False, confidence_weighting=True),
        "SA-LMPE + gate + weights": dataclasses.replace(base, confidence_gate=True, confidence_weighting=True),
    }
    corr = Correspondences.create(uv, run.points, run.ds.camera, init["q"], init["t"], conf)

    def refined(cfg, schedule=None) -> dict:
        res = salmpe(corr, schedule, config=cfg)
        return {**score_poses(run, np.asarray(res.q), np.asarray(res.t), valid),
                "outliers_per_image": cv_fold.outliers_per_image(np.all(np.isfinite(uv), -1), res.inliers, valid)}

    out = {"RANSAC PnP only": score_poses(run, init["q"], init["t"], valid)}
    out.update({name: refined(cfg) for name, cfg in variants.items()})
    tune = _tuning_images(run, settings)
    ds = run.ds
    tuned = tune_schedule(tune["corr"], ds.q[tune["idx"]], ds.t[tune["idx"]], config=base, steps=settings.tune_steps,
                          lr=settings.tune_lr, softness_px=settings.mask_softness_px, progress=progress)
    paper = {k: float(getattr(base, k)) for k in tuned.schedule}
    out["SA-LMPE, run's schedule"] = {**refined(base), "schedule": paper}
    out["SA-LMPE, tuned schedule"] = {**refined(base, schedule_of(tuned.schedule, base)), "schedule": tuned.schedule}
    figures.loss_curves({"mean S (smooth mask), tuning images": [h["S"] for h in tuned.history]},
                        run.dir / "figures" / "schedule_tuning.png", "mean S")
    return {"variants": out, "tuning": {"n_images": int(len(tune["idx"])), "history": tuned.history,
                                        "grad_initial": tuned.history[0]["grad"]}}


def part_finetune(run: Run, settings: AblationConfig, progress: bool, cached: dict, save: Callable[[dict], None]) -> dict:
    """The variants one by one, each saved as it finishes (``save``), ``cached`` ones skipped."""
    _, lm = run.nets()
    cfg, ds = run.cfg, run.ds
    decoder = pose_loss_decoder(cfg)
    task = landmark_task(ds, run.points, cfg, run.truth)
    sample = with_pose(task.sample, ds.q, ds.t)
    out = dict(cached)
    if "none" not in out:
        out["none"] = {**evaluate(run, *predict_held(run, lm, decoder)), "steps": 0}
        save(out)
    for name, (w_hm, w_pose) in FINETUNE_VARIANTS.items():
        if name in out:
            continue
        w_pose = settings.mix_pose_weight if w_pose is None else w_pose
        result = finetune(
            task, lm, sample, run.train_idx, run.points, ds.camera, hm=cfg.heatmaps, decoder=decoder,
            pose_config=cfg.pose, steps=settings.finetune_steps, lr=settings.finetune_lr,
            batch_size=settings.batch_size, heatmap_weight=w_hm, pose_weight=w_pose, seed=settings.seed,
            workers=settings.workers, normalise=name == "mixed", progress=progress, desc=f"finetune ({name})",
        )
        out[name] = {**evaluate(run, *predict_held(run, result.variables, decoder)), "steps": settings.finetune_steps,
                     "history": result.history}
        save(out)
    curves = {f"{k}: {term} loss": [h[f"{term}_loss"] for h in v["history"]]
              for k, v in out.items() if "history" in v for term in ("heatmap", "pose")
              if v["history"] and v["history"][0][f"{term}_loss"] is not None}
    figures.loss_curves(curves, run.dir / "figures" / "finetune_losses.png", "loss on the training batch")
    return {**out, "decoder": decoder}


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def calibration(predicted: np.ndarray, actual: np.ndarray) -> dict:
    """How the predicted error (the covariance's RMS) matches the actual one."""
    ok = np.isfinite(predicted) & np.isfinite(actual) & (predicted > 0)
    p, a = predicted[ok], actual[ok]
    if len(p) < 2:
        return {"n": int(len(p))}
    return {
        "n": int(len(p)),
        "median_actual_over_predicted": float(np.median(a / p)),
        # For a calibrated 3D Gaussian error, P(|e| <= RMS) = P(chi2_3 <= 3) = 0.61.
        "fraction_within_predicted": float(np.mean(a <= p)),
        "spearman": float(np.corrcoef(_ranks(p), _ranks(a))[0, 1]),
    }


def part_sensitivity(run: Run, settings: AblationConfig, progress: bool) -> dict:
    lmp, init, ref = _npz(run, "landmarks_pred.npz"), _npz(run, "init.npz"), _npz(run, "refined.npz")
    valid = lmp["valid"]
    corr = Correspondences.create(lmp["uv"][valid], run.points, run.ds.camera, init["q"][valid], init["t"][valid],
                                  lmp["confidence"][valid])
    inf = landmark_influence(corr, config=run.cfg.pose, chunk=settings.batch_size)
    # A derivative needs a usable pose whose final round converged (the implicit adjoint's premise).
    used = inf["valid"] & inf["lm_converged"]
    if not used.any():
        raise JaxposeInputError(f"{run.dir}: no held-out image has a valid pose with a converged final round; "
                                "no influence to average")
    names = read_landmarks(run.dir / "landmarks.json").names
    rot, trans = inf["rotation"][used].mean(0), inf["translation"][used].mean(0)
    figures.influence_bars(names, {"rotation (rad/px)": rot, "translation (S_T/px)": trans},
                           run.dir / "figures" / "landmark_influence.png", "mean |d pose / d z_i|")
    q_gt, t_gt = run.ds.q[run.held][valid], run.ds.t[run.held][valid]
    rep_err = {k: np.asarray(v) for k, v in _per_image_errors(q_gt, t_gt, ref["q"][valid], ref["t"][valid]).items()}
    std = ref["pose_std"][valid]
    predicted_r, predicted_t = np.linalg.norm(std[:, :3], axis=1), np.linalg.norm(std[:, 3:], axis=1)
    figures.calibration_plot({"rotation error (deg)": (predicted_r, rep_err["E_R_deg"]),
                              "translation error (m)": (predicted_t, rep_err["E_T_m"])},
                             run.dir / "figures" / "pose_calibration.png")
    return {
        "landmarks": list(names),
        "influence_rotation_rad_per_px": rot.tolist(),
        "influence_translation_per_px": trans.tolist(),
        "n_images": int(used.sum()),
        "calibration_rotation": calibration(predicted_r, rep_err["E_R_deg"]),
        "calibration_translation": calibration(predicted_t, rep_err["E_T_m"]),
    }


def _per_image_errors(q_gt, t_gt, q, t) -> dict:
    return {"E_R_deg": rotation_error_deg(jnp.asarray(q_gt), jnp.asarray(q)),
            "E_T_m": translation_error(jnp.asarray(t_gt), jnp.asarray(t))}


# --- the report -------------------------------------------------------------------------------


def _f(x, digits=4) -> str:
    return "–" if x is None else f"{x:.{digits}g}"


def ablation_markdown(result: dict) -> str:
    parts = result["parts"]
    lines = ["# Pose ablations", ""]
    if "decoders" in parts:
        lines += ["## Decoders (held-out fold)", "", "| decoder | landmark px mean | median | S RANSAC | S SA-LMPE |",
                  "| --- | --- | --- | --- | --- |"]
        for name, r in parts["decoders"]["result"].items():
            lines.append(f"| {name} | {_f(r['landmark_px_mean'])} | {_f(r['landmark_px_median'])} | "
                         f"{_f(r['init']['S'])} | {_f(r['refined']['S'])} |")
        lines.append("")
    if "refinement" in parts:
        ref = parts["refinement"]["result"]
        lines += ["## Refinement (held-out fold, the run's landmarks)", "",
                  "| variant | S | S_R | S_T | median S | outliers / image |", "| --- | --- | --- | --- | --- | --- |"]
        for name, r in ref["variants"].items():
            lines.append(f"| {name} | {_f(r['S'])} | {_f(r['S_R'])} | {_f(r['S_T'])} | {_f(r['S_median'])} | "
                         f"{_f(r.get('outliers_per_image'))} |")
        sched = ref["variants"]["SA-LMPE, tuned schedule"]["schedule"]
        first, best = ref["tuning"]["history"][0], min(ref["tuning"]["history"], key=lambda h: h["S"])
        lines += ["", f"Tuned on {ref['tuning']['n_images']} training-fold images (smooth mask, unrolled): "
                  + ", ".join(f"{k} {_f(v)}" for k, v in sched.items())
                  + f"; their mean S {_f(first['S'])} -> {_f(best['S'])}.", ""]
    if "finetune" in parts:
        ft = parts["finetune"]["result"]
        lines += [f"## Fine-tuning the landmark net (decoder {ft['decoder']}, held-out fold)", "",
                  "| loss | extra steps | landmark px median | S RANSAC | S SA-LMPE |", "| --- | --- | --- | --- | --- |"]
        for name in ("none",) + tuple(FINETUNE_VARIANTS):
            if name in ft:
                r = ft[name]
                lines.append(f"| {name} | {r['steps']} | {_f(r['landmark_px_median'])} | {_f(r['init']['S'])} | "
                             f"{_f(r['refined']['S'])} |")
        lines.append("")
    if "sensitivity" in parts:
        sen = parts["sensitivity"]["result"]
        lines += ["## Sensitivity and uncertainty", "", "| landmark | rotation (rad/px) | translation (S_T/px) |",
                  "| --- | --- | --- |"]
        for n, r, t in zip(sen["landmarks"], sen["influence_rotation_rad_per_px"], sen["influence_translation_per_px"]):
            lines.append(f"| {n} | {_f(r)} | {_f(t)} |")
        lines += ["", f"Averaged over the {sen['n_images']} held-out images with a valid pose and a converged final "
                  "round (an outlier's influence is 0).",
                  "", "| covariance calibration | median actual / predicted | fraction within predicted (0.61 if "
                  "calibrated) | Spearman |", "| --- | --- | --- | --- |"]
        for label, key in (("rotation", "calibration_rotation"), ("translation", "calibration_translation")):
            c = sen[key]
            lines.append(f"| {label} | {_f(c.get('median_actual_over_predicted'))} | "
                         f"{_f(c.get('fraction_within_predicted'))} | {_f(c.get('spearman'))} |")
        lines.append("")
    figs = [f"![{n}](figures/{n}.png)" for n in ("schedule_tuning", "finetune_losses", "landmark_influence",
                                                 "pose_calibration") if n in result.get("figures", [])]
    return "\n".join(lines + ["## Figures", ""] + figs) + "\n"


def link_from_report(run_dir: Path) -> None:
    """Append (once) a section to report.md that links ablation.md."""
    path = run_dir / "report.md"
    text = path.read_text() if path.exists() else ""
    if REPORT_MARK in text:
        return
    atomic_write_text(path, text.rstrip("\n") + f"\n\n{REPORT_MARK}\n\nSee [ablation.md](ablation.md).\n")


# --- the job ----------------------------------------------------------------------------------


def run(run_dir: Path, settings: AblationConfig, parts: tuple[str, ...], progress: bool = True) -> dict:
    r = open_run(run_dir)
    path = run_dir / "ablation.json"
    result = read_json(path, "ablation record") if path.exists() else {"parts": {}}
    all_settings = config_to_dict(settings)

    def save():
        result["figures"] = sorted(p.stem for p in (run_dir / "figures").glob("*.png"))
        atomic_write_json(path, result)

    for k, name in enumerate(parts, 1):
        mine = {key: all_settings[key] for key in PART_SETTINGS[name]}
        done = result["parts"].get(name)
        if done is not None and done.get("settings") == mine and done.get("finished"):
            print(f"[{k}/{len(parts)}] {name}: done earlier, skipped")
            continue
        print(f"[{k}/{len(parts)}] {name} ...")
        start = time.perf_counter()
        if name == "finetune":
            cached = done["result"] if done is not None and done.get("settings") == mine else {}

            def save_variants(out: dict) -> None:
                result["parts"]["finetune"] = {"settings": mine, "finished": False, "result": out}
                save()

            value = part_finetune(r, settings, progress, cached, save_variants)
        else:
            value = {"decoders": part_decoders, "refinement": part_refinement, "sensitivity": part_sensitivity}[name](
                r, settings, progress)
        seconds = time.perf_counter() - start
        result["parts"][name] = {"settings": mine, "finished": True, "seconds": seconds, "result": value}
        save()
        print(f"[{k}/{len(parts)}] {name}: {seconds:.1f} s")
    save()
    atomic_write_text(run_dir / "ablation.md", ablation_markdown(result))
    link_from_report(run_dir)
    return summary(result)


def summary(result: dict) -> dict:
    """The headline numbers (the last stdout line)."""
    parts, out = result["parts"], {}
    if "decoders" in parts:
        out["S_by_decoder"] = {k: v["refined"]["S"] for k, v in parts["decoders"]["result"].items()}
    if "refinement" in parts:
        out["S_by_refinement"] = {k: v["S"] for k, v in parts["refinement"]["result"]["variants"].items()}
    if "finetune" in parts:
        out["S_by_finetune"] = {k: v["refined"]["S"] for k, v in parts["finetune"]["result"].items() if isinstance(v, dict)}
    return out


def parse_parts(text: str) -> tuple[str, ...]:
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise JaxposeInputError(f"--parts {text!r}: choose from {', '.join(PARTS)}")
    return parts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a finished cv_fold run folder (one fold)")
    add_config_arguments(parser, example="finetune_steps=150")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {', '.join(PARTS)}")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    args = parse_args(parser, argv)
    jax.config.update("jax_enable_x64", True)

    def job() -> dict:
        settings = load_config(args.config, args.overrides, cls=AblationConfig)
        return run(Path(args.run), settings, parse_parts(args.parts), not args.no_progress)

    return run_and_report(job)


if __name__ == "__main__":
    sys.exit(main())
