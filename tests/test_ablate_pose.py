"""Differentiable-pose ablations: the pose loss's gradient, a fine-tuning step, the schedule
tuning's gradient, and the CLI on a small run folder.

Every differentiated refinement uses B = 4 images, 11 landmarks and one pose config, so the
expensive compilation of SA-LMPE's derivative happens once for the module."""

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.spatial.transform import Rotation

from experiments import ablate_pose
from experiments.bench_refine import make_fold
from jaxpose.config import config_to_dict, load_config
from jaxpose.data import fold_indices, open_split
from jaxpose.data.crops import crop_affine
from jaxpose.data.synthetic import write_dataset
from jaxpose.data.tango import LANDMARK_NAMES, TANGO_LANDMARKS
from jaxpose.geometry import Camera
from jaxpose.heatmaps import decode_to_image, gaussian_heatmaps, make_decoder
from jaxpose.io import atomic_write_json
from jaxpose.pose import Correspondences, RefineConfig, ransac_pnp, salmpe
from jaxpose.pose.sensitivity import chunks
from jaxpose.pose.tuning import TUNED_FIELDS, tune_schedule
from jaxpose.train.config import AugmentConfig
from jaxpose.train.loader import stack_samples
from jaxpose.train.loop import initial_state
from jaxpose.train.pose_loss import finetune, finetune_fns, pose_loss_and_grad, with_pose
from jaxpose.train.state import TrainState
from jaxpose.train.tasks import ground_truth, landmark_task

B = 4
# The final round polished to convergence on every image here: the fine-tuning step's test
# starts from an untrained net's landmarks, far from any pose, where the default bound (4)
# leaves some final rounds unconverged, and those carry no gradient (pose_loss_and_grad).
POSE = RefineConfig(max_lm_steps=3, polish_steps=10)
TINY_NET = "{width: 8, stage1_planes: 8, stage1_blocks: 1, stage_modules: [1, 1], stage_blocks: [1, 1], head: quarter}"
# The fine-tuning test's net: one HRNet stage (two branches), the least the net's update compiles.
SMALL_NET = "{width: 8, stage1_planes: 8, stage1_blocks: 1, stage_modules: [1], stage_blocks: [1], head: quarter}"


def perturbed(q_gt, t_gt, seed=0, angle_deg=2.0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(len(q_gt), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    d = Rotation.from_rotvec(np.radians(angle_deg) * axis)
    q = (d * Rotation.from_quat(q_gt, scalar_first=True)).as_quat(scalar_first=True)
    return q * np.sign(q[:, :1]), t_gt * (1 + 0.02 * rng.normal(size=(len(t_gt), 1)))


# --- the pose loss's gradient ---------------------------------------------------------------


@pytest.fixture(scope="module")
def fold():
    # Most residuals beyond delta_min = 1 px, none near eps_min = 4 px.
    f = make_fold(B, seed=12, outlier_rate=0.0, noise_px=0.6, range_m=(4.0, 8.0))
    f["q0"], f["t0"] = perturbed(f["q_gt"], f["t_gt"])
    return f


def loss_and_grad(fold, z):
    corr = Correspondences.create(z, TANGO_LANDMARKS, Camera.speed(), fold["q0"], fold["t0"])
    return pose_loss_and_grad(corr, fold["q_gt"], fold["t_gt"], np.ones(B), POSE)


def test_pose_loss_gradient_matches_finite_differences(fold):
    """d mean S / d landmarks, and through the soft-argmax to the heatmaps, against central
    differences of the same loss."""
    z = fold["points2d"]
    loss, grad = loss_and_grad(fold, z)
    assert np.isfinite(loss) and grad.shape == z.shape and np.all(np.isfinite(grad))
    rng = np.random.default_rng(1)
    v = rng.normal(size=z.shape)
    h = 1e-2  # px: the solves stop at ~1e-10 relative, far below the difference quotient
    fd = (loss_and_grad(fold, z + h * v)[0] - loss_and_grad(fold, z - h * v)[0]) / (2 * h)
    assert abs(fd) > 1e-6
    np.testing.assert_allclose(np.sum(grad * v), fd, rtol=2e-3)

    # Heatmaps of a 64 px crop around each image's landmarks, decoded as in training.
    size, stride = 64, 2
    boxes = np.concatenate([z.min(1), z.max(1)], axis=1)
    affine = np.stack([crop_affine(b, size, 1.25) for b in boxes])
    window = z @ affine[:, :, :2].transpose(0, 2, 1) + affine[:, None, :, 2]
    heat = gaussian_heatmaps(jnp.asarray((window + 0.5) / stride - 0.5), size // stride, size // stride, 1.5)
    decoder = make_decoder("soft_argmax_window", radius=4)

    @jax.jit  # one compilation instead of one per operation, three times over
    def decode(hm):
        return decode_to_image(decoder, hm, jnp.asarray(affine), size)[0]

    uv, pull = jax.vjp(decode, heat)
    loss_h, grad_uv = loss_and_grad(fold, np.asarray(uv))
    (grad_h,) = pull(jnp.asarray(grad_uv))
    w = rng.normal(size=heat.shape) * (np.asarray(heat) > 1e-3)  # where the maps carry weight
    eps = 1e-4
    fd_h = (loss_and_grad(fold, np.asarray(decode(heat + eps * w)))[0]
            - loss_and_grad(fold, np.asarray(decode(heat - eps * w)))[0]) / (2 * eps)
    assert abs(fd_h) > 1e-6
    np.testing.assert_allclose(float(jnp.sum(grad_h * w)), fd_h, rtol=2e-3)


def test_tuned_schedule_gradient_is_finite_and_nonzero(fold):
    """Through the unrolled refinement with the smooth mask, every schedule parameter moves S."""
    f = make_fold(B, seed=5, outlier_rate=0.25, noise_px=1.0, range_m=(4.0, 8.0))
    q0, t0 = perturbed(f["q_gt"], f["t_gt"], seed=2)
    corr = Correspondences.create(f["points2d"], TANGO_LANDMARKS, Camera.speed(), q0, t0, f["confidence"])
    result = tune_schedule(corr, f["q_gt"], f["t_gt"], config=dataclasses.replace(POSE, polish_steps=0), steps=1, lr=0.05,
                           softness_px=8.0, progress=False)  # the unrolled adjoint needs no polish: half the compile
    grad = np.asarray(result.history[0]["grad"])
    assert grad.shape == (len(TUNED_FIELDS),) and np.all(np.isfinite(grad))
    assert np.all(grad != 0), dict(zip(TUNED_FIELDS, grad))
    assert set(result.schedule) == set(TUNED_FIELDS) and all(np.isfinite(list(result.schedule.values())))


# --- a small run folder -----------------------------------------------------------------------


def noisy_landmarks(uv_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Held-out landmark predictions made of the truth: 0.3 px of noise, landmark 3 a gross
    outlier (15 px off, confidence 0.3), the rest at confidence 0.9."""
    uv = uv_true + 0.3 * np.random.default_rng(0).normal(size=uv_true.shape)
    uv[:, 3] += 15.0
    conf = np.where(np.arange(uv.shape[1]) == 3, 0.3, 0.9) * np.ones((len(uv), 1))
    return uv, conf


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A run folder as cv_fold leaves it after its refine stage, without training: held-out
    landmarks are the ground truth with noise and one gross outlier per image."""
    tmp = tmp_path_factory.mktemp("ablate")
    root = tmp / "synthetic"
    write_dataset(root, n=40, seed=2, scale=0.1, progress=False)
    cfg_path = tmp / "tiny.yaml"
    cfg_path.write_text("\n".join([
        f"data: {{root: {root}, n_folds: 6}}",
        f"model: {SMALL_NET}",
        "heatmaps: {input_size: 64, decoder: soft_argmax_window}",
        "train: {fold: 2, epochs: 0, batch_size: 4, lr_step_epochs: [], workers: 2}",
        "pose: {max_lm_steps: 3, polish_steps: 10}",
    ]))
    cfg = load_config(cfg_path)
    assert cfg.pose == POSE
    run = tmp / "run"
    run.mkdir()
    ds = open_split(root, "train")
    _, held = fold_indices(len(ds), 2)
    truth = ground_truth(ds, TANGO_LANDMARKS, cfg.landmarks.margin)
    uv, conf = noisy_landmarks(truth.uv[held])
    init = ransac_pnp(uv, TANGO_LANDMARKS, ds.camera.K, ds.camera.dist, conf, POSE)
    refined = []
    corr = Correspondences.create(uv, TANGO_LANDMARKS, ds.camera, init.q, init.t, conf)
    for idx, real in chunks(len(held), B):  # B rows at a time: the shapes the tests compile for
        res = salmpe(corr.take(idx), config=POSE)
        refined.append({k: np.asarray(v)[:real] for k, v in res._asdict().items()})
    refined = {k: np.concatenate([r[k] for r in refined]) for k in refined[0]}
    atomic_write_json(run / "config.json", config_to_dict(cfg))
    atomic_write_json(run / "stages.json", {s: {"seconds": 0.0, "summary": {}} for s in ("detector", "landmark_net", "refine")})
    atomic_write_json(run / "landmarks.json", {"names": list(LANDMARK_NAMES), "points_m": TANGO_LANDMARKS.tolist()})
    np.savez(run / "ground_truth.npz", **dataclasses.asdict(truth))
    np.savez(run / "boxes.npz", boxes=truth.boxes[held], confidence=np.ones(len(held)), valid=np.ones(len(held), bool))
    np.savez(run / "landmarks_pred.npz", uv=uv, confidence=conf, valid=np.ones(len(held), bool))
    np.savez(run / "init.npz", q=init.q, t=init.t, success=init.success, stage=init.stage)
    np.savez(run / "refined.npz", **refined)
    (run / "report.md").write_text("# a fold\n")
    return cfg, ds, truth, run


@pytest.fixture(scope="module")
def small_task(small_run):
    """The small run's landmark task without colour jitter (both evaluations of a step see
    the same images), and an untrained net's variables."""
    cfg, ds, truth, _ = small_run
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    task = dataclasses.replace(task, augment=AugmentConfig(brightness=0.0, contrast=0.0))
    return task, initial_state(task, cfg.train, 1).variables


def test_one_finetune_step_lowers_the_pose_loss(small_run, small_task):
    cfg, ds, truth, _ = small_run
    task, variables = small_task
    idx = np.arange(B)
    batch, _ = stack_samples([with_pose(task.sample, ds.q, ds.t)(int(i), None) for i in idx], "test")
    fns = finetune_fns(task, cfg.heatmaps, "soft_argmax_window", task.augment)
    # A small step: the untrained net's maps are near zero, which makes the soft-argmax (a
    # ratio of map values) steep in the weights (Adam at 1e-4 already overshoots here).
    state = TrainState.create(task.model.apply, variables, optax.adam(1e-6))
    key = jax.random.key(0)
    q0, t0 = perturbed(ds.q[idx], ds.t[idx], seed=3)  # a fixed initial pose, as RANSAC's is

    def pose_loss(state):
        uv, conf, _ = fns.forward(state, batch, key)
        corr = Correspondences.create(np.asarray(uv), TANGO_LANDMARKS, ds.camera, q0, t0, np.asarray(conf))
        return pose_loss_and_grad(corr, batch["q"], batch["t"], batch["valid"], cfg.pose)

    before, grad = pose_loss(state)
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)
    state, _ = fns.update(state, batch, key, jnp.asarray(grad, jnp.float32), jnp.asarray([0.0, 1.0], jnp.float32))
    after, _ = pose_loss(state)
    assert after < before


def test_pose_loss_finetuning_is_a_function_of_its_inputs_and_seed(small_run, small_task):
    """Issue 14 item 5: two runs of a short fine-tuning with the pose loss (RANSAC and SA-LMPE
    in the loop, loader threads) give the same parameters, losses and poses."""
    cfg, ds, _, run_dir = small_run
    task, variables = small_task
    train_idx, _ = fold_indices(len(ds), 2)
    sample = with_pose(task.sample, ds.q, ds.t)

    def once():
        result = finetune(task, variables, sample, train_idx, TANGO_LANDMARKS, ds.camera, hm=cfg.heatmaps,
                          decoder="soft_argmax_window", pose_config=cfg.pose, steps=2, lr=1e-6, batch_size=B,
                          heatmap_weight=1.0, pose_weight=1.0, seed=3, workers=2, progress=False)
        fns = finetune_fns(task, cfg.heatmaps, "soft_argmax_window", task.augment)
        state = TrainState.create(task.model.apply, result.variables, optax.adam(1e-6))
        batch, _ = stack_samples([sample(int(i), None) for i in train_idx[:B]], "test")
        uv, conf, _ = (np.asarray(a) for a in fns.forward(state, batch, jax.random.key(0)))
        init = ransac_pnp(uv, TANGO_LANDMARKS, ds.camera.K, ds.camera.dist, conf, cfg.pose)
        res = salmpe(Correspondences.create(uv, TANGO_LANDMARKS, ds.camera, init.q, init.t, conf), config=cfg.pose)
        return result, np.asarray(res.q), np.asarray(res.t)

    (first, q1, t1), (second, q2, t2) = once(), once()
    assert first.history == second.history
    assert all(h["pose_loss"] > 0 for h in first.history)  # the pose term took part
    leaves1, leaves2 = jax.tree.leaves(first.variables), jax.tree.leaves(second.variables)
    assert all(np.array_equal(a, b) for a, b in zip(leaves1, leaves2))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves1, jax.tree.leaves(variables)))  # it trained
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(t1, t2)


def test_cli_writes_the_sensitivity_part_and_resumes(small_run, capsys):
    _, _, _, run = small_run
    args = ["--run", str(run), "--parts", "sensitivity", "--set", f"batch_size={B}", "--no-progress"]
    assert ablate_pose.main(args) == 0
    out = capsys.readouterr().out
    result = json.loads((run / "ablation.json").read_text())
    sen = result["parts"]["sensitivity"]["result"]
    assert result["parts"]["sensitivity"]["finished"] and sen["landmarks"] == list(LANDMARK_NAMES)
    rot, trans = np.array(sen["influence_rotation_rad_per_px"]), np.array(sen["influence_translation_per_px"])
    assert np.all(np.isfinite(rot)) and np.all(rot >= 0) and rot.max() > 0 and trans.max() > 0
    # Landmark 3 is 15 px off in every image: SA-LMPE drops it, so it moves no pose.
    assert rot[3] < 1e-3 * rot.max()
    cal = sen["calibration_rotation"]
    assert cal["n"] > 0 and cal["median_actual_over_predicted"] > 0
    for name in ("landmark_influence", "pose_calibration"):
        image = cv2.imread(str(run / "figures" / f"{name}.png"))
        assert image is not None and image.size > 0 and image.std() > 0, name
    assert "See [ablation.md](ablation.md)" in (run / "report.md").read_text()
    assert "## Sensitivity and uncertainty" in (run / "ablation.md").read_text()
    assert json.loads(out.strip().splitlines()[-1]) == {}
    # A rerun skips the finished part.
    assert ablate_pose.main(args) == 0
    assert "sensitivity: done earlier, skipped" in capsys.readouterr().out
    assert (run / "report.md").read_text().count("## Pose ablations") == 1


def test_cli_names_the_missing_file(tmp_path, small_run, capsys):
    assert ablate_pose.main(["--run", str(tmp_path)]) == 2
    assert f"{tmp_path / 'config.json'}: missing" in capsys.readouterr().err
    # The small run has no trained nets: the parts that need them stop, naming the folder.
    run = small_run[-1]
    assert ablate_pose.main(["--run", str(run), "--parts", "decoders", "--no-progress"]) == 2
    assert f"{run / 'detector' / 'checkpoints'}: no checkpoint" in capsys.readouterr().err
    # A run of ensembles (train.ensemble) is refused before anything is restored.
    import shutil

    ensembles = tmp_path / "ensembles"
    shutil.copytree(run, ensembles)
    config = json.loads((ensembles / "config.json").read_text())
    config["train"]["ensemble"] = 2
    (ensembles / "config.json").write_text(json.dumps(config))
    assert ablate_pose.main(["--run", str(ensembles), "--parts", "decoders", "--no-progress"]) == 2
    assert "this run trains ensembles (train.ensemble = 2)" in capsys.readouterr().err


def test_the_run_is_read_with_the_boxes_its_landmarks_were_cropped_from(tmp_path, small_run):
    """Where cv_fold stored the boxes the landmark net checked (detector.box_candidates), the
    ablations crop from those; an older run's landmarks come from the detector's boxes."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(small_run[-1], run)
    with np.load(run / "boxes.npz") as f:
        detector_boxes = f["boxes"]
    assert np.array_equal(ablate_pose.open_run(run).held_boxes, detector_boxes)
    with np.load(run / "landmarks_pred.npz") as f:
        lmp = dict(f)
    checked = detector_boxes + 7.0
    np.savez(run / "landmarks_pred.npz", **lmp, boxes=checked)
    np.testing.assert_array_equal(ablate_pose.open_run(run).held_boxes, checked)


@pytest.mark.slow
def test_cli_on_a_trained_tiny_run(tmp_path, capsys):
    """Every part on a real cv_fold run (tiny nets, one epoch; its held-out landmarks replaced,
    below): ablation.json, the table, figures."""
    from experiments import cv_fold

    write_dataset(tmp_path / "synthetic", n=40, seed=2, scale=0.1, progress=False)
    train = "{epochs: 1, batch_size: 4, lr_step_epochs: [], workers: 2}"
    (tmp_path / "tiny.yaml").write_text("\n".join([
        f"data: {{root: {tmp_path / 'synthetic'}, n_folds: 6}}",
        f"model: {TINY_NET}",
        "heatmaps: {input_size: 64, decoder: soft_argmax_window}",
        f"train: {train}",
        f"detector: {{input_size: 64, model: {TINY_NET}, train: {train}}}",
        "pose: {max_lm_steps: 3, polish_steps: 10}",
    ]))
    run = tmp_path / "run"
    cv_args = ["--config", str(tmp_path / "tiny.yaml"), "--fold", "2", "--out", str(run), "--no-progress"]
    assert cv_fold.main(cv_args) == 0
    # One-epoch nets give no usable pose (every held-out pose is invalid), and the landmark
    # influences need valid ones: the held-out predictions become small_run's (`noisy_landmarks`:
    # the truth with noise and a gross outlier, so the schedule moves S), and the pose stages
    # run again on them. The nets (decoders, fine-tuning) stay the trained ones.
    truth = np.load(run / "ground_truth.npz")
    _, held = fold_indices(len(truth["uv"]), 2)
    lmp = dict(np.load(run / "landmarks_pred.npz"))
    uv, conf = noisy_landmarks(truth["uv"][held])
    np.savez(run / "landmarks_pred.npz", **{**lmp, "uv": uv, "confidence": conf})
    stages = json.loads((run / "stages.json").read_text())
    atomic_write_json(run / "stages.json", {k: v for k, v in stages.items() if k not in ("init", "refine", "score", "report")})
    assert cv_fold.main(cv_args) == 0
    assert np.load(run / "refined.npz")["valid"].any()
    small = ["--set", "finetune_steps=2", "--set", "batch_size=4", "--set", "tune_images=8", "--set", "tune_steps=2"]
    assert ablate_pose.main(["--run", str(run), "--no-progress"] + small) == 0
    result = json.loads((run / "ablation.json").read_text())
    assert set(result["parts"]) == set(ablate_pose.PARTS)
    assert set(result["parts"]["decoders"]["result"]) == set(ablate_pose.DECODERS)
    assert {"none", "heatmap", "pose", "mixed"} <= set(result["parts"]["finetune"]["result"])
    # The tuning images are training images through the one-epoch nets, whose poses are all
    # unsolvable: a finite gradient (zero here); test_tuned_schedule_gradient_is_finite_and_nonzero
    # checks that it moves on usable ones.
    grad = np.array(result["parts"]["refinement"]["result"]["tuning"]["grad_initial"])
    assert np.all(np.isfinite(grad))
    for name in ("schedule_tuning", "finetune_losses", "landmark_influence", "pose_calibration"):
        image = cv2.imread(str(run / "figures" / f"{name}.png"))
        assert image is not None and image.std() > 0, name
    md = (run / "ablation.md").read_text()
    assert "## Decoders" in md and "## Refinement" in md and "## Fine-tuning" in md
