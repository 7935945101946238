"""experiments.refine (round trip, config, bad input) and experiments.bench_refine on a tiny set."""

import importlib
import json

import numpy as np
import pytest

from experiments import bench_refine, refine
from experiments.bench_refine import make_fold
from jaxpose.geometry import Camera
from jaxpose.pose.box_fit import box_fallback


@pytest.fixture(scope="module")
def corr(tmp_path_factory):
    fold = make_fold(8, seed=20)
    path = tmp_path_factory.mktemp("refine") / "corr.npz"
    np.savez(path, points2d=fold["points2d"], points3d=fold["points3d"], K=fold["K"], confidence=fold["confidence"])
    return path, fold


def test_round_trip(corr, tmp_path, capsys):
    path, fold = corr
    config = tmp_path / "c.yaml"
    config.write_text("data:\n  root: elsewhere\npose:\n  max_lm_steps: 8\n  confidence_gate: true\n")
    out = tmp_path / "out" / "poses.npz"
    rc = refine.main(["--input", str(path), "--output", str(out), "--config", str(config), "--set", "t_max=6",
                      "--set", "pose.delta0=4"])
    assert rc == 0
    timings = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(timings) == {"init_s", "compile_s", "refine_s"} and all(v >= 0 for v in timings.values())
    with np.load(out) as res:
        assert {k: res[k].shape for k in res.files} == {
            "q": (8, 4), "t": (8, 3), "q_init": (8, 4), "t_init": (8, 3), "inliers": (8, 11),
            "valid": (8,), "lm_converged": (8,), "pose_std": (8, 6), "box_fitted": (8,),
        }
        assert all(res[k].dtype == bool for k in ("inliers", "valid", "lm_converged", "box_fitted"))
        assert not res["box_fitted"].any()  # pose.box_fallback_iou is off by default
        assert res["valid"].all() and res["lm_converged"].all()
        rot = 2 * np.arccos(np.clip(np.abs(np.sum(res["q"] * fold["q_gt"], 1)), 0, 1))
        assert np.degrees(rot).max() < 3.0
        q_init, t_init = res["q_init"], res["t_init"]
    assert not list(out.parent.glob(".*tmp*"))  # written atomically, nothing left behind
    # Given initial poses, RANSAC does not run: the initial poses come back unchanged (the
    # same config: the compiled refinement is reused).
    path2 = tmp_path / "with_init.npz"
    with np.load(path) as d:
        np.savez(path2, **dict(d), q_init=q_init, t_init=t_init)
    assert refine.main(["--input", str(path2), "--output", str(tmp_path / "p2.npz"), "--config", str(config),
                        "--set", "t_max=6", "--set", "pose.delta0=4"]) == 0
    with np.load(tmp_path / "p2.npz") as res2:
        np.testing.assert_array_equal(res2["q_init"], q_init)
        t2 = res2["t"]
    # A depth range that starts beyond image 0's pose moves that pose onto its bound, away
    # from the camera (as SA-LMPE's far poses on few points), flagged.
    depth = np.tile([0.0, np.inf], (8, 1))
    depth[0, 0] = 1.5 * fold["t_gt"][0, 2]
    path3 = tmp_path / "with_range.npz"
    with np.load(path2) as d:
        np.savez(path3, **dict(d), depth_range=depth)
    assert refine.main(["--input", str(path3), "--output", str(tmp_path / "p3.npz"), "--config", str(config),
                        "--set", "t_max=6", "--set", "pose.delta0=4"]) == 0
    with np.load(tmp_path / "p3.npz") as res3:
        np.testing.assert_allclose(res3["t"][0, 2], depth[0, 0], rtol=1e-12)
        np.testing.assert_array_equal(res3["t"][1:], t2[1:])
        assert not res3["valid"][0] and res3["valid"][1:].all()
        res3_t = res3["t"]
    # With the box fallback, that invalid pose's translation comes from its landmarks' box:
    # back near the truth; the valid poses keep theirs.
    path4 = tmp_path / "with_size.npz"
    with np.load(path3) as d:
        np.savez(path4, **dict(d), image_size=np.array([1920, 1200]))
    assert refine.main(["--input", str(path4), "--output", str(tmp_path / "p4.npz"), "--config", str(config),
                        "--set", "t_max=6", "--set", "pose.delta0=4", "--set", "pose.box_fallback_iou=0.8"]) == 0
    with np.load(tmp_path / "p4.npz") as res4:
        np.testing.assert_array_equal(res4["box_fitted"], np.arange(8) == 0)
        assert np.linalg.norm(res4["t"][0] - fold["t_gt"][0]) < 0.03 * np.linalg.norm(fold["t_gt"][0])
        np.testing.assert_array_equal(res4["t"][1:], t2[1:])
        assert not res4["valid"][0]
        q4, t4, valid4 = res4["q"], res4["t"], res4["valid"]
    # The fallback grows the points' box by the config's landmarks.margin. It grows the model's
    # box alike, so the fit hardly depends on it (~3e-8 relative here), but the fit is that margin's.
    assert refine.main(["--input", str(path4), "--output", str(tmp_path / "p6.npz"), "--config", str(config),
                        "--set", "t_max=6", "--set", "pose.delta0=4", "--set", "pose.box_fallback_iou=0.8",
                        "--set", "landmarks.margin=0.3"]) == 0
    with np.load(tmp_path / "p6.npz") as res6, np.load(path4) as d:
        camera = Camera(K=d["K"], dist=np.zeros(5), width=1920, height=1200)
        t_wide, fitted = box_fallback(q4, res3_t, valid4, d["points3d"], d["points2d"], camera, 0.3, 0.8)
        np.testing.assert_array_equal(res6["box_fitted"], fitted)
        np.testing.assert_allclose(res6["t"], t_wide, rtol=1e-12)
        assert not np.allclose(res6["t"][0], t4[0], rtol=1e-12, atol=0)
    assert refine.main(["--input", str(path3), "--output", str(tmp_path / "p5.npz"),
                        "--set", "pose.box_fallback_iou=0.8"]) == 2
    assert "pose.box_fallback_iou needs the 'image_size' array" in capsys.readouterr().err


def _bad(path, tmp_path, **changes):
    with np.load(path) as d:
        arrays = dict(d)
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    return bad


@pytest.mark.parametrize(
    "changes, named",
    [
        ({"K": None}, "K"),
        ({"points3d": np.zeros((10, 3))}, "points3d"),
        ({"K": np.full((3, 3), np.nan)}, "K"),
        ({"points2d": np.zeros((8, 11, 3))}, "points2d"),
        ({"points2d": np.full((8, 11, 2), "x")}, "points2d"),
        ({"confidence": np.ones((8, 10))}, "confidence"),
        ({"q_init": np.zeros((8, 4))}, "t_init"),
        ({"depth_range": np.ones((8, 3))}, "depth_range"),
        ({"depth_range": np.tile([2.0, 1.0], (8, 1))}, "depth_range"),
        ({"depth_range": np.tile([np.nan, 1.0], (8, 1))}, "depth_range' rows [0, 1, 2, 3, 4]"),
        ({"image_size": np.array([1920.5, 1200])}, "image_size"),
        ({"image_size": np.array([1920, 1200, 3])}, "image_size"),
    ],
)
def test_bad_input_names_the_array(corr, tmp_path, capsys, changes, named):
    bad = _bad(corr[0], tmp_path, **changes)
    assert refine.main(["--input", str(bad), "--output", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert named in err and not (tmp_path / "o.npz").exists()


def test_unknown_setting_names_valid_keys(corr, tmp_path, capsys):
    assert refine.main(["--input", str(corr[0]), "--output", str(tmp_path / "o.npz"), "--set", "deltaa=3"]) == 2
    err = capsys.readouterr().err
    assert "deltaa" in err and "delta0" in err


def _importable(name: str) -> bool:
    try:
        importlib.import_module(name)
        return True
    except ImportError:
        return False


def test_bench_paths_and_ceres_check(capsys):
    """The benchmark's JAX, OpenCV and scipy paths on a tiny set, and its check against the
    Ceres loop (one run); without the bench extra's pycolmap and pyceres the check is
    skipped, after the other paths ran. The benchmark runs at the check's bound of 100 LM
    steps, so the check's program is the benchmark's, read back from the compilation cache
    (one XLA compilation instead of two: 22 -> 12 s alone)."""
    ceres = _importable("pycolmap") and _importable("pyceres")
    assert bench_refine.main(["--n", "8", "--repeats", "1", "--steps-sweep", "", "--polish-sweep", "",
                              "--n-slow", "4", "--max-lm-steps", "100"]
                             + (["--check-n", "8"] if ceres else ["--skip-ceres"])) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    by_method = {r["method"].split(" (")[0]: r for r in summary["rows"]}
    assert by_method["jaxpose SA-LMPE"]["S"] < by_method["RANSAC PnP"]["S"]
    if not ceres:
        pytest.skip("the Ceres check needs pycolmap and pyceres (the bench extra)")
    assert summary["check"]["pass_1e-6"] and summary["check"]["inlier_masks_differ"] == 0
