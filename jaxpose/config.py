"""Experiment configuration: YAML files loaded into typed, frozen dataclasses.

One ``Config`` holds a section per pipeline stage. A YAML file sets any subset of the
fields; ``--set section.field=value`` overrides on the command line (the value is parsed
as YAML, so ``--set data.scale=0.5`` gives a float and ``--set data.skip_bad=true`` a
bool). Unknown keys and values of the wrong type are errors that name the valid keys or
the expected type, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, Sequence, TypeVar

import yaml

from jaxpose.errors import JaxposeInputError, check_count, check_number
from jaxpose.pose.config import RefineConfig
from jaxpose.train.config import DetectorConfig, HeatmapConfig, ModelConfig, TrainConfig

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the images are and how they are read."""

    root: str = "data/synthetic"  # a SPEED or SPEED+ folder (layout detected)
    scale: float = 1.0  # images are resized by this on reading; K is scaled to match
    n_folds: int = 6
    skip_bad: bool = False  # log and skip unreadable images and bad label entries
    # Decoded images kept in memory, up to this many MiB per process (0: none): the two
    # nets' trainings read every image once per epoch each. The synthetic 960x600 set's 6000
    # images take 3.2 GiB; real SPEED's 12000 (1920x1200, 2.2 MiB each) 26 GiB, of which the
    # default keeps ~15%.
    cache_mb: float = 4096.0


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic set that is generated when ``data.root`` does not exist yet."""

    n: int = 1200
    seed: int = 0
    scale: float = 0.25


@dataclasses.dataclass(frozen=True)
class LandmarksConfig:
    """Triangulation of the landmark model and the ground-truth boxes built on it."""

    annotations: str = "landmarks_2d.json"  # relative to data.root unless absolute
    margin: float = 0.1  # ground-truth boxes grow by this fraction of their size per side
    min_views: int = 2
    min_ray_angle_deg: float = 1.0  # a landmark seen from directions closer than this is degenerate
    max_steps: int = 200


@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of the pipeline, a section per stage. The defaults are the paper's
    (``configs/speed_hrnet_w32.yaml``); ``configs/quick.yaml`` is the CPU default."""

    data: DataConfig = DataConfig()
    synthetic: SyntheticConfig = SyntheticConfig()
    landmarks: LandmarksConfig = LandmarksConfig()
    model: ModelConfig = ModelConfig()
    heatmaps: HeatmapConfig = HeatmapConfig()
    detector: DetectorConfig = DetectorConfig()
    train: TrainConfig = TrainConfig()
    pose: RefineConfig = RefineConfig()


@dataclasses.dataclass(frozen=True)
class AblationConfig:
    """Settings of ``experiments.ablate_pose`` (loaded on their own, ``--set field=value``:
    they do not change a run, so they are not part of the run's ``Config``, and adding them
    there would make every existing run folder's config.json differ). The defaults are
    sized for the quick config's fold (160 held-out images, the quick net) on 2 CPU cores."""

    # Fine-tuning: extra Adam steps from the trained landmark net, per variant (heatmap loss
    # only, pose loss only, both); the batch size also fixes the chunk of every
    # differentiated refinement (one compilation).
    finetune_steps: int = 150
    finetune_lr: float = 1e-4
    batch_size: int = 8
    # In the mixed loss each term is divided by its value on the first batch; this weighs
    # the pose term's relative change against the heatmap term's.
    mix_pose_weight: float = 1.0
    # Schedule tuning: training-fold images, Adam steps on log delta0, log eps0, logit lambda.
    tune_images: int = 160
    tune_steps: int = 25
    tune_lr: float = 0.05
    mask_softness_px: float = 1.0  # the smooth outlier mask's half-width while tuning
    lmpe_delta: float = 1.0  # "LMPE with a fixed delta": this delta, no outlier removal
    seed: int = 0
    workers: int = 2

    def __post_init__(self):
        for key, minimum in (("batch_size", 1), ("tune_images", 1), ("finetune_steps", 0), ("tune_steps", 0)):
            check_count(key, getattr(self, key), minimum)
        for key in ("finetune_lr", "tune_lr", "mask_softness_px", "lmpe_delta"):
            check_number(key, getattr(self, key), 0.0)  # finite: an inf rate is no rate
        check_number("mix_pose_weight", self.mix_pose_weight, 0.0, low_ok=True)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """``value`` as type ``tp``, or an error naming ``where`` and the expected type."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise JaxposeInputError(f"{where}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return build_config(tp, value, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise JaxposeInputError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except JaxposeInputError:
                pass
        raise JaxposeInputError(f"{where}: {value!r} fits none of {_type_name(tp)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise JaxposeInputError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise JaxposeInputError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise JaxposeInputError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise JaxposeInputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 reads exponents without a dot (1e-8, as json.dumps writes them) as strings.
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise JaxposeInputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise JaxposeInputError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported config field type {tp!r}")


def build_config(cls: type[T], values: dict, where: str, base: Any = None) -> T:
    """``base`` (default: ``cls()``) with the fields in ``values`` replaced."""
    base = cls() if base is None else base
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise JaxposeInputError(
            f"{where}: unknown key(s) {unknown}; valid keys of {cls.__name__} are {names}"
        )
    kwargs = {}
    for name, value in values.items():
        key = f"{where}.{name}"
        default = getattr(base, name)
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            # A section given in part keeps the rest of its defaults.
            kwargs[name] = build_config(type(default), value, key, base=default)
        else:
            kwargs[name] = _coerce(value, hints[name], key)
    try:
        return dataclasses.replace(base, **kwargs)
    except JaxposeInputError as e:  # a section's own check (__post_init__): say which section
        raise JaxposeInputError(f"{where}: {e}") from e


def _set_path(tree: dict, dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for p in parents:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise JaxposeInputError(f"--set {dotted}: {p!r} is a value, not a section")
    node[leaf] = value


def parse_overrides(overrides: Sequence[str]) -> dict:
    """``["a.b=1", "c=x"]`` -> ``{"a": {"b": 1}, "c": "x"}``, values parsed as YAML."""
    tree: dict = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise JaxposeInputError(f"--set {item!r}: expected section.field=value")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as e:
            raise JaxposeInputError(f"--set {item!r}: value is not valid YAML ({e})") from e
        _set_path(tree, key.strip(), value)
    return tree


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(
    path: str | Path | None = None, overrides: Sequence[str] = (), cls: type[T] = Config
) -> T:
    """Defaults, then the YAML file at ``path``, then the ``--set`` overrides."""
    values: dict = {}
    where = "config"
    if path is not None:
        path = Path(path)
        where = str(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except OSError as e:
            raise JaxposeInputError(f"{path}: cannot read config ({e})") from e
        except yaml.YAMLError as e:
            raise JaxposeInputError(f"{path}: malformed YAML ({e})") from e
        if loaded is not None and not isinstance(loaded, dict):
            raise JaxposeInputError(f"{path}: expected a mapping of sections at the top level")
        values = loaded or {}
    values = _merge(values, parse_overrides(overrides))
    return build_config(cls, values, where)


def config_to_dict(cfg: Any) -> dict:
    """Plain nested dict (for writing next to a run's outputs)."""
    return dataclasses.asdict(cfg)


def add_config_arguments(parser, default: str | None = None, example: str = "landmarks.margin=0.1") -> None:
    """The ``--config`` and ``--set`` flags every experiment takes: ``default`` the config file
    used without ``--config`` (None: the built-in defaults); ``example`` an override (a flat
    settings class, such as the ablation's, takes FIELD=VALUE)."""
    parser.add_argument("--config", default=default, help=f"YAML config file (default: {default or 'built-in defaults'})")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE" if "." in example.split("=")[0] else "FIELD=VALUE",
        help=f"override one config field, e.g. --set {example} (repeatable)",
    )
