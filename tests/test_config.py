import ast
import graphlib
import json
from pathlib import Path

import pytest
import yaml

from jaxpose.config import AblationConfig, Config, config_to_dict, load_config, parse_overrides
from jaxpose.errors import JaxposeInputError
from jaxpose.train.config import HeatmapConfig


def test_default_yaml_spells_out_the_defaults():
    path = Path(__file__).parents[1] / "configs" / "default.yaml"
    assert load_config(path) == Config()
    # Every field written out, not only equal: a field missing from the file also loads as its default.
    assert yaml.safe_load(path.read_text()) == json.loads(json.dumps(config_to_dict(Config())))


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).parents[1] / "configs").glob("*.yaml")))
def test_shipped_configs_load(name):
    # Every key of every shipped config is a field (a typo is an error naming it); only
    # default.yaml is all defaults.
    cfg = load_config(Path(__file__).parents[1] / "configs" / name)
    assert (cfg == Config()) == (name == "default.yaml")


def test_file_then_overrides(tmp_path):
    (tmp_path / "c.yaml").write_text("data:\n  root: /x/speed\nlandmarks:\n  margin: 0.2\n")
    cfg = load_config(tmp_path / "c.yaml", ["landmarks.margin=0.05", "data.skip_bad=true"])
    assert cfg.data.root == "/x/speed" and cfg.data.skip_bad is True
    assert cfg.landmarks.margin == 0.05
    assert cfg.landmarks.min_views == Config().landmarks.min_views  # untouched fields keep defaults
    with pytest.raises(Exception):
        cfg.data.root = "y"  # frozen


def test_int_is_accepted_as_float():
    assert load_config(overrides=["data.scale=1"]).data.scale == 1.0


def test_exponent_without_a_dot_is_a_float(tmp_path):
    # YAML 1.1 reads 1e-8 as a string; json.dumps writes floats that way (a run's config.json).
    assert load_config(overrides=["pose.rtol=1e-8"]).pose.rtol == 1e-8
    cfg = load_config(overrides=["pose.rtol=1e-8", "pose.atol=2.5e-12"])
    (tmp_path / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    assert load_config(tmp_path / "config.json") == cfg


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["landmarks.marign=0.1"], r"unknown key\(s\) \['marign'\]; valid keys of LandmarksConfig are \['annotations', 'margin'"),
        (["dta.root=x"], r"unknown key\(s\) \['dta'\]; valid keys of Config are \['data'"),
        (["data.scale=big"], "config.data.scale: expected a number"),
        (["data.n_folds=2.5"], "config.data.n_folds: expected an integer"),
        (["data.skip_bad=1"], "expected true or false"),
        (["heatmaps.recrop=-1"], "heatmaps.recrop must be an integer >= 0"),
        (["heatmaps.candidates=0"], "heatmaps.candidates must be an integer >= 1"),
        (["detector.model.upsample=-1"], r"config.detector.model: upsample = -1: must be >= 0"),
        (["model.head=full", "model.upsample=1"], r"config.model: upsample = 1: .* 0 with head 'full'"),
        (["model.stem_channels=0"], r"config.model: stem_channels must be >= 1"),
        (["model.head_channels=1"], r"config.model: head_channels = 1: must be >= 2"),
        (["pose.polish_steps=-1"], r"pose.polish_steps must be >= 0"),
        (["pose.valid_min_points=3"], r"pose.valid_min_points must be >= 4"),
        (["pose.valid_min_spread_px=-1"], r"pose.valid_min_spread_px must be >= 0"),
        (["pose.valid_max_rms_px=0"], r"pose.valid_max_rms_px must be > 0"),
        (["pose.valid_max_condition=0"], r"pose.valid_max_condition must be > 0"),
        (["pose.valid_min_depth_m=10", "pose.valid_max_depth_m=5"], r"pose.valid_max_depth_m \(5.0\) must exceed"),
        (["data=3"], "expected a mapping"),
        (["novalue"], "expected section.field=value"),
    ],
)
def test_bad_keys_and_types_are_named(overrides, message):
    with pytest.raises(JaxposeInputError, match=message):
        load_config(overrides=overrides)


def test_unknown_key_in_file_names_the_file(tmp_path):
    (tmp_path / "bad.yaml").write_text("landmarks:\n  margn: 0.1\n")
    with pytest.raises(JaxposeInputError, match=r"bad.yaml.landmarks: unknown key"):
        load_config(tmp_path / "bad.yaml")


def test_parse_overrides_yaml_values():
    assert parse_overrides(["a.b=1", "a.c=[1, 2]", "d=hello"]) == {"a": {"b": 1, "c": [1, 2]}, "d": "hello"}


def _jaxpose_imports(path: Path, modules: set[str]) -> set[str]:
    """The jaxpose modules a file imports, anywhere in it (function-level imports too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxpose"):
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
    return {n for n in names if n in modules}


def test_package_imports_flow_one_way():
    # No module imports one that imports it back (jaxpose.config and jaxpose.pose.config once did).
    package = Path(__file__).parents[1] / "jaxpose"
    files = {".".join(p.relative_to(package.parent).with_suffix("").parts).removesuffix(".__init__"): p
             for p in package.rglob("*.py")}
    graph = {name: _jaxpose_imports(p, set(files)) - {name} for name, p in files.items()}
    assert "jaxpose.pose.config" in graph["jaxpose.config"]
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError naming the cycle


@pytest.mark.parametrize("field, value", [("recrop", 1.5), ("recrop", True), ("recrop", -1), ("candidates", 2.0),
                                          ("candidates", True), ("candidates", 0)])
def test_heatmap_counts_from_python_are_integers(field, value):
    """The YAML loader already refuses a float for an int field; a Python caller is caught here."""
    with pytest.raises(JaxposeInputError, match=f"heatmaps.{field} must be an integer"):
        HeatmapConfig(**{field: value})


@pytest.mark.parametrize("cls, overrides, message", [
    (Config, ["heatmaps.sigma=0"], "heatmaps.sigma must be a finite number > 0"),
    (Config, ["heatmaps.beta=0.5"], "heatmaps.beta must be a finite number >= 1"),
    (Config, ["heatmaps.radius=0"], "heatmaps.radius must be an integer >= 1"),
    (Config, ["heatmaps.dark_blur_sigma=-1"], "heatmaps.dark_blur_sigma must be a finite number >= 0"),
    (Config, ["detector.sigma=.inf"], "detector.sigma must be a finite number > 0"),
    (Config, ["detector.size_weight=-1"], "detector.size_weight must be a finite number >= 0"),
    (Config, ["detector.radius=0"], "detector.radius must be an integer >= 1"),
    (Config, ["train.bn_stats_images=-8"], "bn_stats_images must be an integer >= 0"),
    (Config, ["train.ensemble=0"], "ensemble must be an integer >= 1"),
    (Config, ["train.ema_decay=1.0"], r"ema_decay must be in \[0, 1\) \(0: no moving average\), got 1.0"),
    (Config, ["detector.train.ema_decay=-0.1"], r"ema_decay must be in \[0, 1\)"),
    (Config, ["detector.train.ensemble=-1"], "ensemble must be an integer >= 1"),
    (Config, ["pose.box_fallback_iou=1.5"], r"pose.box_fallback_iou must be in \[0, 1\]"),
    (Config, ["detector.train.bn_stats_images=4"], "bn_stats_images = 4 holds no batch of batch_size = 16"),
    (AblationConfig, ["tune_lr=.inf"], "tune_lr must be a finite number > 0"),
    (AblationConfig, ["finetune_lr=0"], "finetune_lr must be a finite number > 0"),
    (AblationConfig, ["mask_softness_px=.nan"], "mask_softness_px must be a finite number > 0"),
    (AblationConfig, ["mix_pose_weight=-1"], "mix_pose_weight must be a finite number >= 0"),
    (AblationConfig, ["batch_size=0"], "batch_size must be an integer >= 1"),
    (AblationConfig, ["tune_steps=-1"], "tune_steps must be an integer >= 0"),
])
def test_numbers_are_checked_where_the_config_is_read(cls, overrides, message):
    with pytest.raises(JaxposeInputError, match=message):
        load_config(overrides=overrides, cls=cls)


def test_a_zero_pose_weight_is_a_setting():
    assert load_config(overrides=["mix_pose_weight=0"], cls=AblationConfig).mix_pose_weight == 0
