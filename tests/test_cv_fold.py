"""experiments.cv_fold end to end on a tiny config: every stage, the report, resume after a kill."""

import contextlib
import io
import json
import textwrap
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cv_fold
from jaxpose.config import load_config
from jaxpose.errors import JaxposeInputError
from jaxpose.pose.ransac import PnPInit
from jaxpose.pose.vote import attitude_vote
from jaxpose.report import tables

TINY_NET = "{width: 8, stage1_planes: 8, stage1_blocks: 1, stage_modules: [1, 1], stage_blocks: [1, 1], head: quarter}"
TINY_TRAIN = "{epochs: 1, batch_size: 4, lr_step_epochs: [], workers: 2, checkpoint_every: 100}"


def tiny_args(tmp_path, root):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "\n".join(
            [
                f"data: {{root: {root}, n_folds: 6}}",
                "synthetic: {n: 40, seed: 2, scale: 0.1}",
                f"model: {TINY_NET}",
                # Two chains of passes: RANSAC gets 2 x 2 candidates per landmark; the first
                # chain's two test views also run one by one as view voters.
                "heatmaps: {input_size: 64, candidates: 2, first_margin: [1.4, 1.15], test_rotations: 2, view_voters: true}",
                f"train: {TINY_TRAIN}",
                # Two boxes per image from the training window and one from a larger one, which
                # the landmark net checks.
                f"detector: {{input_size: 64, input_height: 32, test_windows: [[96, 64]], loss: softmax_kl, "
                f"box_candidates: 2, model: {TINY_NET}, "
                f"train: {TINY_TRAIN}}}",
                # The quick config's fallback for invalid poses (one-epoch nets give many), and
                # its SA-LMPE from RANSAC's consensus set.
                "pose: {max_lm_steps: 3, box_fallback_iou: 0.8, refine_from_inliers: true}",
            ]
        )
    )
    return ["--config", str(cfg), "--no-progress"]


@pytest.fixture(scope="module")
def killed_then_resumed(tmp_path_factory):
    """A run killed in the init stage (after both networks trained), then run again; one
    held-out image is unreadable."""
    from jaxpose.data import fold_indices
    from jaxpose.data.synthetic import write_dataset

    tmp = tmp_path_factory.mktemp("cv")
    write_dataset(tmp / "synthetic", n=40, seed=2, scale=0.1, progress=False)
    _, held = fold_indices(32, 2)
    (tmp / "synthetic" / "images" / "train" / f"img{held[1] + 1:06d}.jpg").write_bytes(b"corrupt")
    args = tiny_args(tmp, tmp / "synthetic") + ["--fold", "2", "--out", str(tmp / "run")]
    original = cv_fold.stage_init

    def killed(*a, **k):
        raise KeyboardInterrupt("killed")

    cv_fold.stage_init = killed
    try:
        with pytest.raises(KeyboardInterrupt):
            cv_fold.main(args)
    finally:
        cv_fold.stage_init = original
    stages_after_kill = json.loads((tmp / "run" / "stages.json").read_text())
    ckpt_files = sorted(p.stat().st_mtime_ns for p in (tmp / "run" / "detector").rglob("*") if p.is_file())
    # Resumed here, not in a test, so that every test sees the finished run whatever ran before it.
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cv_fold.main(args)
    return tmp, args, stages_after_kill, ckpt_files, code, out.getvalue()


def test_resumes_at_the_stage_it_reached(killed_then_resumed):
    tmp, args, stages_after_kill, ckpt_files, code, out = killed_then_resumed
    assert list(stages_after_kill) == ["data", "landmarks", "ground_truth", "detector", "landmark_net"]
    assert code == 0
    for stage in stages_after_kill:
        assert f"{stage}: done earlier" in out
    assert "init: done earlier" not in out
    # The trained detector was not touched again.
    assert sorted(p.stat().st_mtime_ns for p in (tmp / "run" / "detector").rglob("*") if p.is_file()) == ckpt_files
    metrics = json.loads(out.strip().splitlines()[-1])
    assert metrics == json.loads((tmp / "run" / "metrics.json").read_text())
    with np.load(tmp / "run" / "landmarks_pred.npz") as f:
        assert f["candidates_uv"].shape[2:] == (4, 2)
        np.testing.assert_array_equal(f["uv"], f["candidates_uv"][:, :, 0])
        lm_boxes, choice, box_scores = f["boxes"], f["box_choice"], f["box_scores"]
    with np.load(tmp / "run" / "boxes.npz") as f:
        assert f["candidate_boxes"].shape == (len(choice), 4, 4)
        np.testing.assert_array_equal(f["candidate_window"], [[64, 32], [64, 32], [96, 64], [96, 64]])
        np.testing.assert_array_equal(f["boxes"], f["candidate_boxes"][:, 0])
        np.testing.assert_array_equal(lm_boxes, f["candidate_boxes"][np.arange(len(choice)), choice])
    assert box_scores.shape == (len(choice), 4) and np.all(np.isfinite(box_scores))
    assert metrics["boxes_switched"] == int((choice > 0).sum())
    # The view voters: two of them, each with its own candidates, RANSAC and SA-LMPE; each
    # image's pose is the one the vote chose.
    with np.load(tmp / "run" / "landmarks_pred.npz") as f:
        assert f["voter_uv"].shape == (len(choice), 2, 11, 2, 2) and f["voter_confidence"].shape == (len(choice), 2, 11, 2)
        readable = f["valid"]
    with np.load(tmp / "run" / "refined.npz") as f:
        vote_q, weight, pick, q = f["vote_q"], f["vote_weight"], f["vote_choice"], f["q"]
        points2d, inliers, seen, start_q = f["points2d"], f["inliers"], f["refined_from"], f["start_q"]
    with np.load(tmp / "run" / "init.npz") as f:
        # The pooled poses' points and start are RANSAC's; a voted pose's are its voter's own.
        np.testing.assert_array_equal(points2d[pick == 0], f["points2d"][pick == 0])
        np.testing.assert_array_equal(start_q[pick == 0], f["q"][pick == 0])
        init = PnPInit(**{k: f[k] for k in PnPInit._fields})
    # SA-LMPE refined from RANSAC's consensus set (pose.refine_from_inliers) where RANSAC's pose
    # is valid: the paper's outlier count is of the points it removed from those, the other
    # count of every usable point the pose leaves out.
    pose_cfg = load_config(args[1], []).pose
    np.testing.assert_array_equal(seen[pick == 0], np.all(np.isfinite(init.refinement_points(pose_cfg)), -1)[pick == 0])
    assert not (inliers & ~seen).any()
    excluded = (np.all(np.isfinite(points2d), -1) & ~inliers)[readable].sum(1).mean()
    assert metrics["excluded_per_image"] == pytest.approx(excluded)
    assert metrics["outliers_per_image"] == pytest.approx((seen & ~inliers)[readable].sum(1).mean())
    assert metrics["outliers_per_image"] <= metrics["excluded_per_image"]
    assert vote_q.shape == (len(choice), 3, 4) and np.all(weight[:, 0] == 11) and np.all(weight[:, 1:] <= 11)
    np.testing.assert_array_equal(pick, attitude_vote(jnp.asarray(vote_q), jnp.asarray(weight), 0.3))
    np.testing.assert_array_equal(q, vote_q[np.arange(len(q)), pick])
    assert metrics["voted"] == int((pick[readable] > 0).sum())
    assert not np.allclose(vote_q[:, 1], vote_q[:, 2])  # the voters' own poses
    assert 0 <= metrics["detection_checked"]["iou_mean"] <= 1


def test_the_papers_outlier_count_is_of_the_points_sa_lmpe_refined_from():
    """With pose.refine_from_inliers (the quick config) SA-LMPE never sees RANSAC's outliers:
    a gross outlier RANSAC left out counts among the points the pose leaves out, not among
    the outliers SA-LMPE removed (the paper's 0.7 per image)."""
    from jaxpose.data.tango import TANGO_LANDMARKS
    from jaxpose.geometry import Camera, project

    cfg = load_config(str(cv_fold.QUICK_CONFIG), [])
    assert cfg.pose.refine_from_inliers
    camera, points = Camera.speed(), np.asarray(TANGO_LANDMARKS, float)
    q, t = np.array([[0.9, 0.3, -0.2, 0.25]]), np.array([[0.2, -0.1, 12.0]])
    q /= np.linalg.norm(q)
    uv = np.array(project(jnp.asarray(q), jnp.asarray(t), jnp.asarray(points)[None], camera))
    uv[0, 3] += 60.0
    conf, boxes = np.ones(uv.shape[:2]), np.asarray(cv_fold.landmark_boxes(jnp.asarray(uv), camera, 0.1))
    init, chosen_conf, depth = cv_fold.initial_poses(cfg, camera, points, uv, conf, boxes)
    assert init.valid[0] and not init.inliers[0, 3] and init.inliers[0].sum() == 10
    out = cv_fold.refined_poses(cfg, camera, points, init, chosen_conf, depth, uv)
    assert out["refined_from"][0].sum() == 10 and not out["refined_from"][0, 3]
    np.testing.assert_array_equal(out["start_q"], init.q)
    valid = np.array([True])
    assert cv_fold.outliers_per_image(out["refined_from"], out["inliers"], valid) == 0
    assert cv_fold.outliers_per_image(np.all(np.isfinite(out["points2d"]), -1), out["inliers"], valid) == 1


def test_a_fold_without_a_readable_image_is_an_error_that_names_it(killed_then_resumed, tmp_path):
    import shutil

    from jaxpose.data import fold_indices, open_training_split

    tmp, args, *_ = killed_then_resumed
    for name in ("boxes.npz", "init.npz", "refined.npz"):
        shutil.copy(tmp / "run" / name, tmp_path)
    with np.load(tmp / "run" / "landmarks_pred.npz") as f:
        np.savez(tmp_path / "landmarks_pred.npz", **{k: f[k] for k in f.files} | {"valid": np.zeros_like(f["valid"])})
    cfg = load_config(args[1], [])
    ds = open_training_split(cfg.data)
    _, held = fold_indices(len(ds), 2, cfg.data.n_folds)
    with pytest.raises(JaxposeInputError, match=f"{tmp_path}: none of its 6 held-out images was readable"):
        cv_fold.fold_metrics(2, tmp_path, cv_fold.load_truth(tmp / "run"), held, ds, 0.1)


def test_metrics_report_and_figures(killed_then_resumed):
    tmp, args, *_ = killed_then_resumed
    m = json.loads((tmp / "run" / "metrics.json").read_text())
    # 32 training images: a sixth of each half is 6, less the unreadable one.
    assert m["fold"] == 2 and m["n_images"] == 5 and m["skipped_images"] == 1
    for key in ("iou_mean", "iou_median"):
        assert 0.0 <= m["detection"][key] <= 1.0
    assert m["landmarks"]["err_px_median"] > 0
    for section in ("init", "refined"):
        for key in ("S", "S_R", "S_T", "E_R_deg_mean", "E_R_deg_median", "E_T_m_mean", "E_T_m_median"):
            assert np.isfinite(m[section][key]), (section, key)
        assert len(m[section]["t_abs_m_mean"]) == 3 and len(m[section]["t_abs_m_median"]) == 3
    assert m["outliers_per_image"] >= 0
    assert set(m["timings_s"]) == set(cv_fold.STAGES)
    assert len(m["scores_over_rounds"]["S"]) == 1 + 10  # the initial pose, then each round
    report = (tmp / "run" / "report.md").read_text()
    assert "| Mean E_R (deg) |" in report and "paper, CV on real SPEED" in report
    # The tiny config's view voters vote: the refined column says so; without the vote it is SA-LMPE's.
    assert m["vote"] is True and "| metric | RANSAC init | SA-LMPE, then the vote |" in report
    assert f"| Outliers SA-LMPE removed per image | – | {m['outliers_per_image']:.4f} | 0.7000 |" in report
    assert "| metric | RANSAC init | SA-LMPE |" in tables.table1({**m, "vote": False})
    assert "(1 unreadable, skipped)" in report
    # Invalid poses are counted and, like the challenge, scored with the others (the next test).
    assert 0 <= m["invalid_poses"] <= m["n_images"] and 0 <= m["lm_converged_rate"] <= 1
    assert f"{m['invalid_poses']} refined poses are flagged invalid" in report
    for name in ("detections", "poses", "reprojection_errors", "scores_over_rounds"):
        image = cv2.imread(str(tmp / "run" / "figures" / f"{name}.png"))
        assert image is not None and image.size > 0 and image.std() > 0, name
        assert f"figures/{name}.png" in report


def test_refined_poses_score_against_the_labels(killed_then_resumed):
    """metrics.json's refined S is the score of the poses in refined.npz (not a copy of init)."""
    tmp, *_ = killed_then_resumed
    from jaxpose.data import fold_indices, open_split
    from jaxpose.metrics import pose_report

    ds = open_split(tmp / "synthetic", "train")
    _, held = fold_indices(len(ds), 2)
    ref = np.load(tmp / "run" / "refined.npz")
    valid = np.load(tmp / "run" / "landmarks_pred.npz")["valid"]
    assert ref["valid"].dtype == bool and ref["lm_converged"].shape == valid.shape
    m = json.loads((tmp / "run" / "metrics.json").read_text())
    got = pose_report(ds.q[held][valid], ds.t[held][valid], ref["q"][valid], ref["t"][valid])
    assert got["S"] == pytest.approx(m["refined"]["S"])
    # The box fallback took only invalid poses' translations (their rotations are SA-LMPE's).
    fitted = ref["box_fitted"]
    # (The one-epoch nets put every landmark at one point, whose box fixes nothing: the fit's
    # own cases are tests/test_pose_box_fit.py's.)
    assert fitted.dtype == bool and not (fitted & ref["valid"]).any()
    assert json.loads((tmp / "run" / "stages.json").read_text())["refine"]["summary"]["box_fitted"] == int(fitted.sum())
    assert m["box_fitted"] == int(fitted[valid].sum())


def test_the_refine_stage_votes_only_where_the_config_asks(killed_then_resumed, tmp_path):
    """With heatmaps.view_voters off, the refine stage ignores the voters a run stored and
    returns the pooled poses, the ones the vote saw as its pose 0."""
    import dataclasses
    import shutil

    from jaxpose.data import open_training_split
    from jaxpose.landmarks import read_landmarks

    tmp, args, *_ = killed_then_resumed
    run = tmp / "run"
    for name in ("init.npz", "landmarks_pred.npz"):
        shutil.copy(run / name, tmp_path)
    cfg = load_config(args[1], [])
    off = dataclasses.replace(cfg, heatmaps=dataclasses.replace(cfg.heatmaps, view_voters=False))
    points = np.asarray(read_landmarks(run / "landmarks.json").points)
    summary = cv_fold.stage_refine(off, open_training_split(cfg.data), points, tmp_path)
    with np.load(tmp_path / "refined.npz") as pooled, np.load(run / "refined.npz") as voted:
        assert "vote_choice" not in pooled.files and "voted" not in summary
        np.testing.assert_array_equal(pooled["q"], voted["vote_q"][:, 0])


def test_a_voted_pose_carries_its_voters_points(killed_then_resumed, monkeypatch):
    """Where the vote takes a view voter's pose, every array of it is that voter's: its
    RANSAC's points (which metrics.json's outlier count reads), its inliers and its pose."""
    from jaxpose.data import open_training_split
    from jaxpose.landmarks import read_landmarks

    tmp, args, *_ = killed_then_resumed
    run = tmp / "run"
    cfg = load_config(args[1], [])
    ds = open_training_split(cfg.data)
    points = np.asarray(read_landmarks(run / "landmarks.json").points)
    with np.load(run / "refined.npz") as f:
        pooled = {k: f[k] for k in f.files if not k.startswith("vote_")}
    with np.load(run / "landmarks_pred.npz") as f:
        voter_uv, voter_conf = f["voter_uv"], f["voter_confidence"]
    boxes = cv_fold.crop_boxes(run)
    monkeypatch.setattr(cv_fold, "attitude_vote", lambda q, w, tol: np.full(len(q), 2))  # the second voter
    out = cv_fold.voted_poses(cfg, ds.camera, points, pooled, voter_uv, voter_conf, boxes)
    init, conf, depth = cv_fold.initial_poses(cfg, ds.camera, points, voter_uv[:, 1], voter_conf[:, 1], boxes)
    alone = cv_fold.refined_poses(cfg, ds.camera, points, init, conf, depth, voter_uv[:, 1, :, 0])
    assert set(out) == set(pooled) | {"vote_choice", "vote_q", "vote_weight"}
    for k in pooled:
        np.testing.assert_array_equal(out[k], alone[k], err_msg=k)
    np.testing.assert_array_equal(out["points2d"], init.points2d)
    assert not np.array_equal(out["points2d"], pooled["points2d"])


@pytest.mark.parametrize("windows, checked", [("[]", None), ("[[96, 64]]", [0, 2])])
def test_a_resume_checks_the_stored_boxes_its_settings_ask_for(killed_then_resumed, tmp_path, windows, checked):
    """detector.box_candidates and test_windows are runtime settings: set to 1 box per window
    on a resume after the detector stage (which stored two from each of two windows), the
    landmark net checks the top box of each window asked for; with the training window
    alone, nothing: the first crops are the detector's top boxes."""
    import shutil

    tmp, args, *_ = killed_then_resumed
    run = tmp_path / "run"
    shutil.copytree(tmp / "run", run)
    stages = json.loads((run / "stages.json").read_text())
    kept = {k: v for k, v in stages.items() if k in ("data", "landmarks", "ground_truth", "detector")}
    (run / "stages.json").write_text(json.dumps(kept))
    out = args[args.index("--out") + 1]
    resumed = [a if a != out else str(run) for a in args] + ["--set", "detector.box_candidates=1",
                                                            "--set", f"detector.test_windows={windows}"]
    assert cv_fold.main(resumed) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    # Each stage records the settings it ran with; config.json, this run's.
    record = json.loads((run / "stages.json").read_text())
    assert record["detector"]["settings"]["detector.box_candidates"] == 2
    assert record["landmark_net"]["settings"]["detector.box_candidates"] == 1
    assert record["landmark_net"]["settings"]["detector.test_windows"] == json.loads(windows)
    assert json.loads((run / "config.json").read_text())["detector"]["box_candidates"] == 1
    with np.load(run / "landmarks_pred.npz") as f, np.load(run / "boxes.npz") as b:
        assert b["candidate_boxes"].shape[1] == 4
        if checked is None:
            assert "box_choice" not in f and "boxes_switched" not in metrics
            np.testing.assert_array_equal(f["boxes"], b["boxes"])
        else:
            assert f["box_scores"].shape == (len(f["boxes"]), len(checked))
            picked = b["candidate_boxes"][:, checked][np.arange(len(f["boxes"])), f["box_choice"]]
            np.testing.assert_array_equal(f["boxes"], picked)
            assert metrics["boxes_switched"] == int((f["box_choice"] > 0).sum())


@pytest.mark.parametrize("asked, columns", [(2, [0, 1, 2, 3]), (1, [0, 2])])
def test_a_rerun_init_takes_the_stored_candidates_its_settings_ask_for(killed_then_resumed, tmp_path, asked, columns):
    """heatmaps.candidates is a runtime setting: the init and refine stages rerun with one
    candidate per chain (the landmark_net stage stored two from each of two chains, and two
    per view voter) run RANSAC on the first of each chain and of each voter, as a prediction
    with that setting would have given them."""
    import shutil

    from jaxpose.data import open_training_split
    from jaxpose.landmarks import read_landmarks

    tmp, args, *_ = killed_then_resumed
    run = tmp / "run"
    for name in ("landmarks_pred.npz", "boxes.npz"):
        shutil.copy(run / name, tmp_path)
    cfg = load_config(args[1], [f"heatmaps.candidates={asked}"])
    ds = open_training_split(cfg.data)
    points = np.asarray(read_landmarks(run / "landmarks.json").points)
    cv_fold.stage_init(cfg, ds, points, tmp_path)
    with np.load(run / "landmarks_pred.npz") as f:
        assert int(f["candidates_per_chain"]) == 2 and f["candidates_uv"].shape[2] == 4
        uv, conf = f["candidates_uv"][:, :, columns], f["candidates_confidence"][:, :, columns]
    expected, _, _ = cv_fold.initial_poses(cfg, ds.camera, points, uv, conf, cv_fold.crop_boxes(tmp_path))
    with np.load(tmp_path / "init.npz") as f:
        assert f["choice"].max() < len(columns)
        for k in ("q", "t", "valid", "choice", "points2d"):
            np.testing.assert_array_equal(f[k], getattr(expected, k), err_msg=k)
    cv_fold.stage_refine(cfg, ds, points, tmp_path)
    with np.load(run / "landmarks_pred.npz") as f:
        voter_uv, voter_conf = f["voter_uv"][:, 0, :, :asked], f["voter_confidence"][:, 0, :, :asked]
    init, conf, depth = cv_fold.initial_poses(cfg, ds.camera, points, voter_uv, voter_conf, cv_fold.crop_boxes(tmp_path))
    voter = cv_fold.refined_poses(cfg, ds.camera, points, init, conf, depth, voter_uv[:, :, 0])
    with np.load(tmp_path / "refined.npz") as f:
        np.testing.assert_array_equal(f["vote_q"][:, 1], voter["q"])


@pytest.mark.parametrize(
    "per_chain, stored, overrides, columns, warns",
    [
        (3, 6, ["heatmaps.candidates=2", "heatmaps.first_margin=[1.6, 1.0]"], [0, 1, 3, 4], False),
        (3, 6, ["heatmaps.candidates=3", "heatmaps.first_margin=[1.6, 1.0]"], [0, 1, 2, 3, 4, 5], False),
        (2, 4, ["heatmaps.candidates=3", "heatmaps.first_margin=[1.6, 1.0]"], [0, 1, 2, 3], True),  # more than stored
        (2, 4, ["heatmaps.candidates=2", "heatmaps.first_margin=1.6"], [0, 1, 2, 3], True),  # other chains
        (None, 4, ["heatmaps.candidates=2", "heatmaps.first_margin=[1.6, 1.0]"], [0, 1, 2, 3], False),  # old run, as asked
        (None, 4, ["heatmaps.candidates=1", "heatmaps.first_margin=[1.6, 1.0]"], [0, 1, 2, 3], True),
    ],
)
def test_the_stored_candidate_columns_a_config_asks_for(per_chain, stored, overrides, columns, warns, caplog):
    hm = load_config(None, overrides).heatmaps
    with caplog.at_level("WARNING", logger=cv_fold._log.name):
        got = cv_fold._asked_candidates(per_chain, stored, hm)
    np.testing.assert_array_equal(got, columns)
    assert ("RANSAC uses those" in caplog.text) == warns


@pytest.mark.parametrize("stored, asked, k, warns", [(2, 1, 1, False), (2, 2, 2, False), (2, 3, 2, True)])
def test_the_stored_voter_candidates_a_config_asks_for(stored, asked, k, warns, caplog):
    hm = load_config(None, [f"heatmaps.candidates={asked}"]).heatmaps
    with caplog.at_level("WARNING", logger=cv_fold._log.name):
        assert cv_fold._asked_voter_candidates(stored, hm) == k
    assert ("the voters use those" in caplog.text) == warns


# In a subprocess with the compiler users get: under the suite's
# `--xla_cpu_use_fusion_emitters=false` (tests/conftest.py) the net trained beside the detector
# differs from the one trained alone, deterministically (probably rounding, which Adam amplifies
# on the tiny nets' near-zero gradients). One-stage nets: the least the two train steps compile.
BESIDE_THEN_ALONE = textwrap.dedent(
    """
    import dataclasses, json, sys
    from pathlib import Path
    import jax
    import numpy as np
    from experiments import cv_fold
    from jaxpose.config import load_config
    from jaxpose.data import fold_indices, open_split
    from jaxpose.landmarks import read_landmarks
    from jaxpose.train.loop import train
    from jaxpose.train.tasks import detector_task

    config, fixture_run, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
    one_stage = "{width: 8, stage1_planes: 8, stage1_blocks: 1, stage_modules: [1], stage_blocks: [1], head: quarter}"
    cfg = load_config(config, [f"model={one_stage}", f"detector.model={one_stage}"])
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, fold=2))
    ds = open_split(cfg.data.root, "train")
    train_idx, _ = fold_indices(len(ds), 2)
    points = np.asarray(read_landmarks(fixture_run / "landmarks.json").points)
    truth = cv_fold.load_truth(fixture_run)
    # As cv_fold's run_fold does: the landmark net in a BackgroundTraining thread while the
    # detector trains in the main one; there an ensemble of two (train.ensemble), whose first
    # member must be the single net.
    pair = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, ensemble=2))
    beside = cv_fold.BackgroundTraining(
        lambda on_step: cv_fold.train_landmark_net(pair, ds, points, truth, train_idx, out / "beside", False, on_step))
    train(detector_task(ds, cfg, truth), cfg.detector.train, train_idx, out / "detector", config={}, progress=False)
    members = beside.join().states
    alone = cv_fold.train_landmark_net(cfg, ds, points, truth, train_idx, out / "alone", False).states[0]

    def equal(a, b):
        pairs = list(zip(*(jax.tree.leaves((s.params, s.batch_stats)) for s in (a, b))))
        return len(pairs), sum(bool(np.array_equal(np.asarray(x), np.asarray(y))) for x, y in pairs)

    leaves, same = equal(alone, members[0])
    print(json.dumps({"steps": [int(alone.step)] + [int(m.step) for m in members], "leaves": leaves, "equal": same,
                      "member1_equal": equal(members[0], members[1])[1],
                      "member1_dir": (out / "beside" / "landmark_net_member1" / "checkpoints").is_dir()}))
    """
)


# Slow (~65 s alone): both paths it compares run by default, the thread beside the detector in
# killed_then_resumed, the nets one after the other in test_distributed's two-process run.
@pytest.mark.slow
def test_the_net_trained_beside_the_detector_is_the_one_trained_alone(killed_then_resumed, tmp_path):
    """cv_fold trains the landmark net in a thread beside the detector; trained alone (as with
    --sequential-training) it has the same parameters, bit for bit. So has the first member of
    an ensemble (``train.ensemble``); the second, seeded one more, has other parameters and its
    own folder."""
    import os
    import subprocess
    import sys

    tmp, args, *_ = killed_then_resumed
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_cpu_use_fusion_emitters=false", "")
    proc = subprocess.run([sys.executable, "-c", BESIDE_THEN_ALONE, args[1], str(tmp / "run"), str(tmp_path)],
                          capture_output=True, text=True, env={**os.environ, "XLA_FLAGS": flags}, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["steps"][0] == result["steps"][1] == result["steps"][2] > 0
    assert result["equal"] == result["leaves"] > 0
    assert result["member1_equal"] < result["leaves"] and result["member1_dir"]


def test_an_ensemble_of_one_net_twice_predicts_as_the_net(killed_then_resumed, tmp_path):
    """The landmark_net stage with an ensemble (stacked variables, averaged maps) of the run's
    own net twice writes the predictions the net alone writes: boxes checked, landmarks and
    their candidates. One test view and no voters: the one-epoch net's flat maps, averaged over
    two views, have near-ties that the ensemble's rounding resolves either way."""
    import dataclasses
    import shutil

    from jaxpose.data import fold_indices, open_training_split
    from jaxpose.landmarks import read_landmarks

    tmp, args, *_ = killed_then_resumed
    run = tmp / "run"  # the landmark_net stage finished before the kill
    cfg = load_config(args[1], [])
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, fold=2),
                              heatmaps=dataclasses.replace(cfg.heatmaps, test_rotations=1, view_voters=False))
    ds = open_training_split(cfg.data)
    train_idx, held = fold_indices(len(ds), 2, cfg.data.n_folds)
    points = np.asarray(read_landmarks(run / "landmarks.json").points)
    truth = cv_fold.load_truth(run)
    net = cv_fold.train_landmark_net(cfg, ds, points, truth, train_idx, run, False)  # restored, not trained
    assert not net.ensemble
    twice = cv_fold.Trained(net.states * 2)
    assert twice.ensemble and jax.tree.leaves(twice.variables)[0].shape[0] == 2
    for name, nets in (("one", net), ("two", twice)):
        (tmp_path / name).mkdir()
        shutil.copy(run / "boxes.npz", tmp_path / name)
        cv_fold.stage_landmark_net(cfg, ds, points, truth, train_idx, held, tmp_path / name, False, trained=lambda n=nets: n)
    with np.load(tmp_path / "one" / "landmarks_pred.npz") as one, np.load(tmp_path / "two" / "landmarks_pred.npz") as two:
        assert sorted(one.files) == sorted(two.files) and "candidates_uv" in one.files and "box_choice" in one.files
        for k in one.files:
            np.testing.assert_allclose(two[k], one[k], atol=1e-3, err_msg=k)


def test_background_training_stops_at_its_next_step_and_passes_errors_on():
    steps = []

    def endless(on_step):
        while True:
            steps.append(len(steps))
            on_step(len(steps))

    background = cv_fold.BackgroundTraining(endless)
    while not steps:
        pass
    background.stop()  # returns: the thread ended at its next step
    n = len(steps)
    time.sleep(0.05)  # a thread still running would append in this time
    assert n >= 1 and len(steps) == n

    def failing(on_step):
        raise FloatingPointError("diverged")

    with pytest.raises(FloatingPointError, match="diverged"):
        cv_fold.BackgroundTraining(failing).join()
    assert cv_fold.BackgroundTraining(lambda on_step: "state").join() == "state"


@pytest.mark.parametrize("fold", ["0", "7", "x"])
def test_bad_fold_is_an_error_before_anything_runs(tmp_path, fold, capsys):
    args = tiny_args(tmp_path, tmp_path / "synthetic") + ["--fold", fold, "--out", str(tmp_path / "run")]
    assert cv_fold.main(args) == 2
    assert "--fold" in capsys.readouterr().err
    assert not (tmp_path / "synthetic").exists()


def test_a_run_folder_keeps_its_config_but_records_new_runtime_settings(tmp_path):
    """A setting that decides a model or a pose is refused in a folder run under another value,
    naming it; a runtime setting (here the view voters) is taken, and config.json records it."""
    import dataclasses


    cfg = load_config(str(cv_fold.QUICK_CONFIG), ["heatmaps.view_voters=false"])
    cv_fold._check_run_config(cfg, tmp_path)
    first = (tmp_path / "config.json").read_text()
    cv_fold._check_run_config(cfg, tmp_path)
    assert (tmp_path / "config.json").read_text() == first
    other = dataclasses.replace(cfg, pose=dataclasses.replace(cfg.pose, ransac_reproj_px=2.0))
    with pytest.raises(JaxposeInputError, match="pose.ransac_reproj_px: checkpoint has 3.0, this run has 2.0"):
        cv_fold._check_run_config(other, tmp_path)
    assert (tmp_path / "config.json").read_text() == first
    voting = dataclasses.replace(cfg, heatmaps=dataclasses.replace(cfg.heatmaps, view_voters=True))
    cv_fold._check_run_config(voting, tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["heatmaps"]["view_voters"] is True


def test_the_data_stage_finishes_a_synthetic_set_a_kill_interrupted(tmp_path):
    """A synthetic set whose last file is missing is finished (the images on disk kept); a
    whole one, or a folder the generator did not write (real SPEED), is used as it is."""
    from jaxpose.data.synthetic import SYNTHETIC_LAST_FILE, write_dataset

    root = tmp_path / "synthetic"
    write_dataset(root, n=12, seed=3, scale=0.1, progress=False)
    cfg = load_config(None, [f"data.root={root}", "synthetic.n=12", "synthetic.seed=3", "synthetic.scale=0.1"])
    assert cv_fold.stage_data(cfg, False)["generated"] is False
    labels = (root / "train.json").read_text()
    kept = root / "images" / "train" / "img000001.jpg"
    kept_mtime = kept.stat().st_mtime_ns
    for name in ("train.json", SYNTHETIC_LAST_FILE):
        (root / name).unlink()
    (root / "images" / "train" / "img000002.jpg").unlink()
    summary = cv_fold.stage_data(cfg, False)
    assert summary["generated"] is True and summary["n_rendered"] == 1
    assert (root / "train.json").read_text() == labels and (root / SYNTHETIC_LAST_FILE).exists()
    assert kept.stat().st_mtime_ns == kept_mtime
    speed = tmp_path / "speed"
    speed.mkdir()
    assert cv_fold.stage_data(load_config(None, [f"data.root={speed}"]), False)["generated"] is False
    assert list(speed.iterdir()) == []


def test_missing_annotations_stop_before_training(tmp_path, capsys):
    args = tiny_args(tmp_path, tmp_path / "synthetic") + ["--out", str(tmp_path / "run")]
    assert cv_fold.main(args + ["--set", "landmarks.annotations=none.json"]) == 2
    err = capsys.readouterr().err
    assert "none.json: no landmark annotation file" in err
    assert not (tmp_path / "run" / "detector").exists()


def test_predict_test_writes_and_scores_the_submission(killed_then_resumed):
    from experiments import predict_test
    from jaxpose.metrics import read_submission

    tmp, args, *_ = killed_then_resumed
    assert predict_test.main(["--run", str(tmp / "run")]) == 0
    rows = read_submission(tmp / "run" / "submission.csv")
    test = json.loads((tmp / "synthetic" / "test.json").read_text())
    assert list(rows) == [e["filename"] for e in test]
    summary = json.loads((tmp / "run" / "submission.json").read_text())
    assert summary["folds"] == 1 and summary["splits"]["test"]["n_images"] == len(test)
    assert summary["scores"]["n_images"] == len(test) and np.isfinite(summary["scores"]["S"])


def test_predict_test_needs_a_finished_run(tmp_path, capsys):
    from experiments import predict_test

    assert predict_test.main(["--run", str(tmp_path), "--no-progress"]) == 2
    assert "no finished cv_fold run" in capsys.readouterr().err


def test_fold_all_pools_the_folds_images(killed_then_resumed, tmp_path, monkeypatch, capsys):
    """--fold all: means weighted by the folds' images, counts summed (its folds are the
    tiny run's metrics, the second with another S and half the images)."""

    tmp, *_ = killed_then_resumed
    one = json.loads((tmp / "run" / "metrics.json").read_text())
    two = json.loads(json.dumps(one))
    two["n_images"] = two["refined"]["n_images"] = two["init"]["n_images"] = one["n_images"] // 2
    two["refined"]["S"] = one["refined"]["S"] + 1.0
    # The box check's sections, as a run with detector.box_candidates > 1 writes them.
    for m, iou, switched in ((one, 0.9, 3), (two, 0.6, 5)):
        m["detection_checked"] = {"iou_mean": iou, "iou_median": iou, "iou_below_half": 0.0}
        m["boxes_switched"] = switched
    folds = {1: one, 2: two}
    labels = []
    monkeypatch.setattr(cv_fold, "run_fold", lambda cfg, f, *a, label: labels.append(label) or folds[f])
    agg = cv_fold.run_all(load_config(None, ["data.n_folds=2"]), tmp_path / "all", progress=False)
    assert labels == ["fold 1/2 ", "fold 2/2 "]
    out = capsys.readouterr().out
    assert f"fold 2/2 done: mean S {two['init']['S']:.4f} (RANSAC) -> {two['refined']['S']:.4f} (refined)" in out
    n1, n2 = one["n_images"], two["n_images"]
    assert agg["n_images"] == agg["refined"]["n_images"] == agg["init"]["n_images"] == n1 + n2
    np.testing.assert_allclose(agg["refined"]["S"], one["refined"]["S"] + n2 / (n1 + n2))
    assert agg["invalid_poses"] == 2 * one["invalid_poses"]
    assert agg["skipped_images"] == 2 * one["skipped_images"] == 2
    for k in ("outliers_per_image", "excluded_per_image", "lm_converged_rate", "init_valid_rate"):
        assert agg[k] == pytest.approx(one[k]), k  # the second fold's are the first's
    np.testing.assert_allclose(agg["detection_checked"]["iou_mean"], (0.9 * n1 + 0.6 * n2) / (n1 + n2))
    assert agg["boxes_switched"] == 8
    assert json.loads((tmp_path / "all" / "metrics.json").read_text())["n_images"] == n1 + n2
    report = (tmp_path / "all" / "report.md").read_text()
    assert "(2 unreadable, skipped)" in report and "medians are the folds' medians averaged" in report
    assert f"after the landmark net's check (8 switched) {agg['detection_checked']['iou_mean']:.3f}" in report
    # One row per fold, the second with its own S and the image count.
    rows = [line for line in report.splitlines() if line.startswith(("| 1 |", "| 2 |"))]
    assert len(rows) == 2 and rows[1].startswith(f"| 2 | {n2} |")
    assert f"{two['init']['S']:.4f} → {two['refined']['S']:.4f}" in rows[1] and "0.600 (0.0%)" in rows[1]
    assert "## Figures" not in report  # the aggregate has none
