"""Readers of the SPEED and SPEED+ folder layouts (and of the synthetic set, which is SPEED).

SPEED::

    root/train.json  test.json  real.json  real_test.json   [camera.json]
    root/images/{train,test,real,real_test}/img*.jpg

SPEED+::

    root/camera.json
    root/synthetic/{train,validation}.json  root/synthetic/images/
    root/{lightbox,sunlamp}/test.json       root/{lightbox,sunlamp}/images/

A split is opened as a ``PoseDataset``: filenames, poses (when labelled) and a camera
scaled to the requested image scale; images are read lazily as 8-bit grayscale.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import cv2
import numpy as np

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.io import read_json

log = logging.getLogger(__name__)

Q_KEYS = ("q_vbs2tango", "q_vbs2tango_true")
T_KEY = "r_Vo2To_vbs_true"
# SPEED stores quaternions to ~1e-7; anything this far from unit norm is a corrupt label.
UNIT_QUAT_TOL = 1e-3

SPEED_SPLITS = ("train", "test", "real", "real_test")
SPEEDPLUS_SPLITS = ("synthetic/train", "synthetic/validation", "lightbox", "sunlamp")


@dataclasses.dataclass(frozen=True)
class Labels:
    """The entries of one label file that passed validation, and the ones skipped."""

    filenames: tuple[str, ...]
    q: np.ndarray | None  # (n, 4) unit, scalar first, body -> camera
    t: np.ndarray | None  # (n, 3) metres, body origin in the camera frame
    skipped: tuple[tuple[str, str], ...] = ()  # (entry, reason)


def _entry_name(entry: object, index: int) -> str:
    if isinstance(entry, dict) and isinstance(entry.get("filename"), str):
        return f"entry {index} ({entry['filename']})"
    return f"entry {index}"


def _parse_pose(entry: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    q_key = next((k for k in Q_KEYS if k in entry), None)
    if q_key is None:
        raise ValueError(f"{name}: missing key {' or '.join(map(repr, Q_KEYS))}")
    if T_KEY not in entry:
        raise ValueError(f"{name}: missing key {T_KEY!r}")
    try:
        q = np.asarray(entry[q_key], dtype=np.float64)
        t = np.asarray(entry[T_KEY], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: {q_key!r} and {T_KEY!r} must be lists of numbers") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: {q_key!r} must be 4 finite numbers, got {entry[q_key]!r}")
    if abs(np.linalg.norm(q) - 1.0) > UNIT_QUAT_TOL:
        raise ValueError(f"{name}: {q_key!r} is not a unit quaternion (norm {np.linalg.norm(q):.6g})")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: {T_KEY!r} must be 3 finite numbers, got {entry[T_KEY]!r}")
    if t[2] <= 0:
        raise ValueError(f"{name}: {T_KEY!r} has non-positive depth z = {t[2]} (satellite behind the camera)")
    return q / np.linalg.norm(q), t


def read_labels(path: str | Path, *, labelled: bool, skip_bad: bool = False) -> Labels:
    """Read a SPEED/SPEED+ label file.

    ``labelled``: every entry must carry a pose (train/validation, or a held-out label
    file); otherwise only filenames are read. With ``skip_bad`` a bad entry is logged and
    skipped (and listed in ``Labels.skipped``) instead of raising.
    """
    path = Path(path)
    raw = read_json(path, "label file")
    if not isinstance(raw, list):
        raise JaxposeInputError(f"{path}: expected a JSON list of entries, got {type(raw).__name__}")
    names, qs, ts, skipped = [], [], [], []
    for i, entry in enumerate(raw):
        name = _entry_name(entry, i)
        try:
            if not isinstance(entry, dict) or not isinstance(entry.get("filename"), str):
                raise ValueError(f"{name}: missing key 'filename'")
            if labelled:
                q, t = _parse_pose(entry, name)
                qs.append(q)
                ts.append(t)
            names.append(entry["filename"])
        except ValueError as e:
            if not skip_bad:
                raise JaxposeInputError(f"{path}: {e}") from None
            log.warning("skipping %s: %s", path, e)
            skipped.append((name, str(e)))
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise JaxposeInputError(f"{path}: filename {dup!r} appears more than once")
    return Labels(
        filenames=tuple(names),
        q=np.stack(qs) if labelled and qs else (np.zeros((0, 4)) if labelled else None),
        t=np.stack(ts) if labelled and ts else (np.zeros((0, 3)) if labelled else None),
        skipped=tuple(skipped),
    )


@dataclasses.dataclass(frozen=True)
class Sample:
    filename: str
    image: np.ndarray  # (H, W) uint8
    q: np.ndarray | None
    t: np.ndarray | None


class PoseDataset:
    """One split: filenames, poses (or None), the scaled camera, and lazy image loading."""

    def __init__(
        self,
        labels: Labels,
        image_dir: Path,
        camera: Camera,
        *,
        scale: float = 1.0,
        name: str = "",
        cache_mb: float = 0.0,
    ):
        if not scale > 0:
            raise JaxposeInputError(f"image scale must be positive, got {scale}")
        if not 0 <= cache_mb < float("inf"):
            raise JaxposeInputError(f"data.cache_mb must be a finite number >= 0, got {cache_mb}")
        # Decoded images, kept until the budget is spent (a training draws each image once per
        # epoch in random order, so evicting would not raise the hit rate); shared by the
        # loader's threads.
        self._cache: dict[int, np.ndarray] = {}
        self._cache_left = int(cache_mb * 2**20)
        self._cache_lock = threading.Lock()
        self.labels = labels
        self.image_dir = Path(image_dir)
        self.native_camera = camera
        self.camera = camera if scale == 1.0 else camera.scaled(scale)
        self.scale = scale
        self.name = name

    @property
    def filenames(self) -> tuple[str, ...]:
        return self.labels.filenames

    @property
    def q(self) -> np.ndarray | None:
        return self.labels.q

    @property
    def t(self) -> np.ndarray | None:
        return self.labels.t

    @property
    def has_labels(self) -> bool:
        return self.labels.q is not None

    def __len__(self) -> int:
        return len(self.labels.filenames)

    def __repr__(self) -> str:
        return (
            f"PoseDataset({self.name!r}, n={len(self)}, labelled={self.has_labels}, "
            f"image={self.camera.width}x{self.camera.height})"
        )

    def image_path(self, i: int) -> Path:
        return self.image_dir / self.labels.filenames[i]

    def load_image(self, i: int) -> np.ndarray:
        """The i-th image as (H, W) uint8 at the dataset's scale (read-only if cached)."""
        cached = self._cache.get(i)
        if cached is not None:
            return cached
        image = self._read_image(i)
        with self._cache_lock:
            if image.nbytes <= self._cache_left and i not in self._cache:
                image.setflags(write=False)
                self._cache[i] = image
                self._cache_left -= image.nbytes
        return image

    def _read_image(self, i: int) -> np.ndarray:
        path = self.image_path(i)
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            reason = "file not found" if not path.exists() else "not a readable image"
            raise JaxposeInputError(f"{path}: {reason} (entry {i} of {self.name})")
        native = (self.native_camera.height, self.native_camera.width)
        if image.shape != native:
            raise JaxposeInputError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]} but the camera of {self.name} "
                f"is {native[1]}x{native[0]}"
            )
        if self.scale != 1.0:
            image = cv2.resize(image, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)
        return image

    def __getitem__(self, i: int) -> Sample:
        return Sample(
            filename=self.labels.filenames[i],
            image=self.load_image(i),
            q=None if self.q is None else self.q[i],
            t=None if self.t is None else self.t[i],
        )

    def iter_images(self, indices=None, *, skip_bad: bool = False):
        """Yield ``(index, image)``; with ``skip_bad`` unreadable images are logged and skipped."""
        for i in range(len(self)) if indices is None else indices:
            try:
                yield int(i), self.load_image(int(i))
            except JaxposeInputError as e:
                if not skip_bad:
                    raise
                log.warning("skipping image: %s", e)


def detect_layout(root: str | Path) -> str:
    """``"speed"`` or ``"speedplus"``, from the files present."""
    root = Path(root)
    if not root.is_dir():
        raise JaxposeInputError(f"{root}: dataset folder does not exist")
    if (root / "train.json").is_file() or (root / "test.json").is_file():
        return "speed"
    if (root / "synthetic" / "train.json").is_file() or (root / "lightbox" / "test.json").is_file():
        return "speedplus"
    raise JaxposeInputError(
        f"{root}: neither a SPEED folder (train.json, images/train/) nor a SPEED+ folder "
        "(synthetic/train.json, lightbox/test.json)"
    )


def train_split(root: str | Path) -> str:
    """The labelled training split of a folder: ``train`` (SPEED) or ``synthetic/train`` (SPEED+)."""
    return "train" if detect_layout(root) == "speed" else "synthetic/train"


def _camera_for(root: Path, layout: str) -> Camera:
    cam_file = root / "camera.json"
    if cam_file.is_file():
        return Camera.from_json(cam_file)
    if layout == "speedplus":
        raise JaxposeInputError(f"{cam_file}: SPEED+ folder without camera.json")
    return Camera.speed()


def open_split(
    root: str | Path,
    split: str,
    *,
    scale: float = 1.0,
    skip_bad: bool = False,
    labels_path: str | Path | None = None,
    cache_mb: float = 0.0,
) -> PoseDataset:
    """Open one split of a SPEED or SPEED+ folder, keeping up to ``cache_mb`` of decoded
    images in memory.

    ``labels_path`` reads the poses of an otherwise unlabelled split from a separate file
    (a held-out label file such as the synthetic set's ``test_labels.json``); its
    filenames must match the split's.
    """
    root = Path(root)
    layout = detect_layout(root)
    if layout == "speed":
        if split not in SPEED_SPLITS:
            raise JaxposeInputError(f"{root}: unknown SPEED split {split!r}; valid: {list(SPEED_SPLITS)}")
        label_file, image_dir = root / f"{split}.json", root / "images" / split
        labelled = split in ("train", "real")
    else:
        if split not in SPEEDPLUS_SPLITS:
            raise JaxposeInputError(f"{root}: unknown SPEED+ split {split!r}; valid: {list(SPEEDPLUS_SPLITS)}")
        if split.startswith("synthetic/"):
            label_file, image_dir = root / f"{split}.json", root / "synthetic" / "images"
            labelled = True
        else:
            label_file, image_dir = root / split / "test.json", root / split / "images"
            labelled = False
    if labels_path is not None:
        labels = read_labels(labels_path, labelled=True, skip_bad=skip_bad)
        listed = read_labels(label_file, labelled=False)
        missing = sorted(set(listed.filenames) - set(labels.filenames))
        if missing and not skip_bad:
            raise JaxposeInputError(
                f"{labels_path}: no labels for {len(missing)} image(s) of {label_file}, e.g. {missing[0]!r}"
            )
    else:
        labels = read_labels(label_file, labelled=labelled, skip_bad=skip_bad)
    return PoseDataset(labels, image_dir, _camera_for(root, layout), scale=scale, name=f"{root}:{split}", cache_mb=cache_mb)


def open_training_split(data) -> PoseDataset:
    """The labelled training split of ``data.root`` as a ``DataConfig`` reads it (scale,
    skip_bad, cache_mb): what the commands that train or score folds open."""
    return open_split(data.root, train_split(data.root), scale=data.scale, skip_bad=data.skip_bad,
                      cache_mb=data.cache_mb)
