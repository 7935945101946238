"""The training CLIs end to end on a tiny synthetic set: detector boxes feed the landmark net."""

import json
import sys
from pathlib import Path

import pytest

from experiments import bench_train, train_detector, train_landmarks
from experiments.cli import exit_status
from jaxpose.data.synthetic import write_dataset
from jaxpose.errors import JaxposeInputError

TINY = "{width: 8, stage1_planes: 8, stage1_blocks: 1, stage_modules: [1, 1], stage_blocks: [1, 1], head: quarter}"
TRAIN = "{epochs: 1, batch_size: 4, lr_step_epochs: [], workers: 2, checkpoint_every: 100}"
# The landmark loop is tested in test_train_loop; here 0 epochs checks the CLI's wiring only.
TRAIN_NONE = "{epochs: 0, batch_size: 4, workers: 2}"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, n=30, seed=0, scale=0.1, progress=False)
    return root


def test_detector_then_landmarks_on_its_boxes(root, tmp_path, capsys):
    common = ["--set", f"data.root={root}", "--no-progress"]
    det = train_detector.main(
        common + ["--out", str(tmp_path / "det"), "--set", f"detector.model={TINY}", "--set", f"detector.train={TRAIN}",
                  "--set", "detector.input_size=64"]
    )
    boxes = json.loads((tmp_path / "det" / "heldout_boxes.json").read_text())
    assert len(boxes) == det["boxes"]["n"] == 4 and 0.0 <= det["boxes"]["iou_mean"] <= 1.0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == det
    lm = train_landmarks.main(
        common + ["--out", str(tmp_path / "lm"), "--set", f"model={TINY}", "--set", f"train={TRAIN_NONE}",
                  "--set", "heatmaps.input_size=64", "--boxes", str(tmp_path / "det" / "heldout_boxes.json")]
    )
    assert lm["gt_boxes"]["n"] > 0 and lm["detector_boxes"]["n"] == lm["gt_boxes"]["n"]
    assert lm["detector_boxes"] != lm["gt_boxes"]  # other crops, other predictions
    assert json.loads((tmp_path / "lm" / "eval.json").read_text()) == lm


def test_missing_dataset_says_how_to_make_one(tmp_path, capsys):
    args = ["--set", f"data.root={tmp_path / 'none'}", "--out", str(tmp_path / "o")]
    with pytest.raises(JaxposeInputError, match="make_synthetic"):
        train_landmarks.main(args)
    # As a command: the message on stderr and status 2, not a traceback.
    assert exit_status(lambda: train_landmarks.main(args)) == 2
    err = capsys.readouterr().err
    assert "error: " in err and "make_synthetic" in err


def test_bench_params_only_prints_one_json_line(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"model: {TINY}\nheatmaps: {{input_size: 64}}\n")
    report = bench_train.main(["--params-only", "--config", str(cfg)])
    assert set(report) == {"params"} and 10_000 < report["params"] < 1_000_000
    assert json.loads(capsys.readouterr().out) == report


def test_bench_train_step_times_both_nets_of_the_config(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        f"model: {TINY}\nheatmaps: {{input_size: 64}}\ntrain: {{batch_size: 2}}\n"
        f"detector: {{model: {TINY}, input_size: 64, input_height: 32, train: {{batch_size: 2}}}}\n"
    )
    report = bench_train.main(["--train-step", "--config", str(cfg), "--iters", "1", "--repeats", "2"])
    for net, window in (("landmark_net", [64, 64]), ("detector", [64, 32])):
        r, timed = report[net], report[net]["xla"]  # the config's (default) conv_path
        assert (r["batch"], r["input"], len(timed["runs"]), r["ratio_xla"]) == (2, window, 2, 1.0)
        assert timed["images_per_s"] > 0 and min(timed["runs"]) <= timed["images_per_s"] <= max(timed["runs"])
    assert json.loads(capsys.readouterr().out) == report


def test_bench_against_torch_without_torch_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now raises ImportError
    with pytest.raises(JaxposeInputError, match=r"pip install -e \".\[torch\]\""):
        bench_train.main(["--against-torch", "--cases", "detector"])


@pytest.mark.parametrize("precisions", ["fp16", "", "fp32,fp32", "fp32,bf16,int8"])
def test_bench_against_torch_checks_its_precisions(precisions):
    with pytest.raises(JaxposeInputError, match=f"--precisions '{precisions}'"):
        bench_train.main(["--against-torch", "--precisions", precisions])


@pytest.mark.parametrize("case", ["w32", "quick_landmark_net", "quick_detector"])
def test_torch_twin_has_the_parameter_count_of_the_flax_net(case):
    torch_hrnet = pytest.importorskip("experiments.torch_hrnet")  # the optional torch extra
    from jaxpose.config import load_config
    from jaxpose.models import build_hrnet

    quick = load_config(Path(__file__).resolve().parents[1] / "configs" / "quick.yaml")
    model, n_out, side = {
        "w32": (bench_train.w32_config(quick).model, 11, 256),
        "quick_landmark_net": (quick.model, 11, 128),
        "quick_detector": (quick.detector.model, 3, 128),
    }[case]
    net = torch_hrnet.HRNet(model, n_out)
    assert torch_hrnet.n_params(net) == bench_train.n_params(build_hrnet(model, n_out), (1, side, side, 1))
