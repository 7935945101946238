"""Synthetic SPEED-format dataset: the Tango-like mesh rendered with OpenCV.

The real SPEED images cannot be downloaded, so the pipeline is exercised on images whose
labels are exact by construction: the mesh is built on ``TANGO_LANDMARKS`` and the pose
labels follow the SPEED convention (``p = R(q) X + t``, 0-based pixels), so projecting the
landmarks with ``jaxpose.geometry.project`` lands on the rendered corners and tips.

Rendering is a painter's algorithm over convex parts (exact order from the parts'
separating planes, back-face culling within a part), flat Lambert + Blinn-Phong shading,
supersampled ``SUPERSAMPLE`` x in each axis and box-filtered down. OpenCV's own LINE_AA
polygon fill was not used: it grows polygons by ~0.7 px and shifts them by ~0.1 px, a bias
the labels would not share; the supersampled fill is unbiased to ~0.1 px.

Every image draws its randomness from ``np.random.default_rng([seed, split_id, index])``,
so any image can be regenerated alone, and an interrupted run resumes by skipping images
already on disk.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from jaxpose.data.folds import in_frame
from jaxpose.data.tango import (
    LANDMARK_NAMES,
    MATERIAL_SOLAR,
    TANGO_LANDMARKS,
    TANGO_MESH,
    Mesh,
)
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry.camera import SPEED_PIXEL_PITCH_M, Camera
from jaxpose.geometry.host import camera_to_pixels_np, project_np, quat_to_rotmat_np
from jaxpose.io import atomic_write, atomic_write_json

GENERATOR_VERSION = "2"
SPLIT_IDS = {"train": 0, "test": 1}
# Random streams that belong to the whole set rather than to one image.
_STREAM_CLOSEUP_DESIGN, _STREAM_EARTH, _STREAM_CLICKS = 2, 3, 4

SUPERSAMPLE = 4
JPEG_QUALITY = 95
N_ANNOTATED = 9
CLOSEUP_POOL_DISTANCE_RATIO = 1.25
DISTANCE_RANGE_M = (3.0, 45.0)  # log-uniform: ~1k to ~500k object pixels at full resolution
CLOSEUP_DISTANCE_RANGE_M = (4.5, 6.0)
# At most this fraction of the model's bounding radius may leave the frame; < 1 lets a few
# per cent of the images (mostly close ones) lose a landmark or two at the border.
FRAMING = 0.8
SPACE_PROBABILITY = 0.5
AMBIENT = 0.2  # earthshine and scattered light: shadowed faces stay visible
SUN_TOWARD_CAMERA_BIAS = 0.8  # most SPEED images are lit from the camera's side
EXPOSURE_RANGE = (0.8, 1.15)
BLUR_SIGMA_FULL_RES_PX = (0.5, 2.5)
READ_NOISE_DN = (0.5, 3.0)
SHOT_NOISE_DN_PER_DN = 0.03
SOLAR_CELLS = 8  # cells along each panel edge
SOLAR_GAP_M = 0.006
N_EARTH_TEXTURES = 4
MAX_EARTH_TEXTURE_PX = 2048
AUTO_WORKERS_MIN_IMAGES = 200
# The generator's arguments, written first; the annotations, written last: a set holding
# the first but not the last was interrupted (write_dataset finishes it).
SYNTHETIC_META = "synthetic_meta.json"
SYNTHETIC_LAST_FILE = "landmarks_2d.json"

# Per material (MATERIAL_BODY, _SOLAR, _PANEL, _ANTENNA): albedo, specular weight, shininess.
_ALBEDO = np.array([0.75, 0.4, 0.55, 0.8])
_SPECULAR = np.array([0.35, 0.6, 0.15, 0.5])
_SHININESS = np.array([20.0, 60.0, 8.0, 30.0])
_SOLAR_GAP_DARKNESS = 0.35

_MODEL_CENTRE = 0.5 * (TANGO_MESH.vertices.min(axis=0) + TANGO_MESH.vertices.max(axis=0))
_MODEL_RADIUS = float(np.linalg.norm(TANGO_MESH.vertices - _MODEL_CENTRE, axis=1).max())

_ARGUMENT_KEYS = ("generator_version", "seed", "scale", "n", "test_fraction", "click_sigma_px")


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3) (normalised 4D Gaussian), scalar part >= 0."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _view_direction(q: np.ndarray) -> np.ndarray:
    """Unit direction from the satellite to a camera looking at it along +z, body frame."""
    return -quat_to_rotmat_np(q)[2]


def _farthest_views(views: np.ndarray, k: int) -> list[int]:
    """Greedy farthest-point selection on unit view directions, starting from row 0:
    well-spread views make the triangulation well conditioned for every landmark."""
    chosen = [0]
    nearest = views @ views[0]
    for _ in range(k - 1):
        nxt = int(np.argmin(nearest))
        chosen.append(nxt)
        nearest = np.maximum(nearest, views @ views[nxt])
    return chosen


def closeup_attitudes(seed: int, k: int = N_ANNOTATED, n_candidates: int = 4096) -> np.ndarray:
    """(k, 4) attitudes for the designated close-ups, with view directions far apart."""
    rng = np.random.default_rng([seed, _STREAM_CLOSEUP_DESIGN])
    candidates = np.array([random_quaternion(rng) for _ in range(n_candidates)])
    views = np.array([_view_direction(q) for q in candidates])
    return candidates[_farthest_views(views, k)]


def closeup_indices(n_train: int, k: int = N_ANNOTATED) -> list[int]:
    """Training indices of the designated close-ups, spread over the set (distinct for n_train >= k)."""
    return [(2 * j + 1) * n_train // (2 * k) for j in range(k)]


@dataclasses.dataclass(frozen=True)
class EarthView:
    """Which Earth texture, how it maps onto the image, and the limb (u, v, radius) or None."""

    texture: int
    affine: np.ndarray  # (2, 3): output pixel -> texture pixel
    gain: float
    limb: tuple[float, float, float] | None


@dataclasses.dataclass(frozen=True)
class Scene:
    """Everything needed to render one image: the render is a pure function of it."""

    q: np.ndarray  # (4,) scalar-first, body -> camera
    t: np.ndarray  # (3,) body origin in the camera frame, metres
    sun: np.ndarray  # (3,) unit vector towards the sun, camera frame
    exposure: float
    earth: EarthView | None
    blur_sigma: float  # output pixels
    read_noise: float  # DN
    noise_seed: int


def _value_noise(
    rng: np.random.Generator, size: int, base_cells: int, octaves: int, persistence: float = 0.6
) -> np.ndarray:
    """Multi-octave value noise in [0, 1]: bicubic upsampling of random grids."""
    total = np.zeros((size, size), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = base_cells * 2**octave
        if cells >= size // 2:
            break
        grid = rng.random((cells + 1, cells + 1), dtype=np.float32)
        total += amplitude * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        amplitude *= persistence
    return (total - total.min()) / (total.max() - total.min())


def _soft_threshold(field: np.ndarray, fraction: float, softness: float) -> np.ndarray:
    """0 .. 1 mask covering about ``fraction`` of the field, with soft edges."""
    level = np.quantile(field[::8, ::8], 1.0 - fraction)
    return np.clip((field - level) / softness + 0.5, 0.0, 1.0)


def earth_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A (size, size) float32 Earth seen from orbit, in [0, 1]: ocean, land, clouds."""
    land = _soft_threshold(_value_noise(rng, size, 4, 9), rng.uniform(0.2, 0.5), 0.02)
    terrain = _value_noise(rng, size, 24, 6, persistence=0.7)
    cover = _soft_threshold(_value_noise(rng, size, 8, 9, persistence=0.65), rng.uniform(0.15, 0.4), 0.15)
    ground = (1 - land) * (0.12 + 0.06 * terrain) + land * (0.25 + 0.35 * terrain)
    return (ground * (1 - cover) + 0.9 * cover).astype(np.float32)


def _earth_texture_size(camera: Camera) -> int:
    return int(min(MAX_EARTH_TEXTURE_PX, 2 * math.hypot(camera.width, camera.height)))


def sample_earth_view(rng: np.random.Generator, camera: Camera, texture_size: int) -> EarthView:
    """A random rotated, zoomed crop of one texture; half the time with the limb in view."""
    width, height = camera.width, camera.height
    half_diag = 0.5 * math.hypot(width, height)
    max_zoom = min(1.0, (0.5 * texture_size - 2) / half_diag)
    zoom = rng.uniform(0.5, 1.0) * max_zoom  # texture pixels per image pixel
    angle = rng.uniform(0, 2 * np.pi)
    reach = zoom * half_diag
    centre = rng.uniform(reach, texture_size - reach, size=2)
    rot = zoom * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    image_centre = np.array([(width - 1) / 2, (height - 1) / 2])
    affine = np.hstack([rot, (centre - rot @ image_centre)[:, None]])
    limb = None
    if rng.random() < 0.5:
        radius = rng.uniform(1.2, 4.0) * width
        offset = rng.uniform(-0.4, 0.3) * height  # < 0: the image centre is over the Earth
        phi = rng.uniform(0, 2 * np.pi)
        cu, cv = image_centre + (radius + offset) * np.array([np.cos(phi), np.sin(phi)])
        limb = (float(cu), float(cv), float(radius))
    return EarthView(
        texture=int(rng.integers(N_EARTH_TEXTURES)), affine=affine, gain=rng.uniform(0.55, 1.0), limb=limb
    )


def render_earth(view: EarthView, textures: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """(H, W) float32 radiance in DN of the Earth background."""
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    img = cv2.warpAffine(textures[view.texture], view.affine, (width, height), flags=flags)
    img *= 255.0 * view.gain
    if view.limb is not None:
        cu, cv, radius = view.limb
        u = np.arange(width, dtype=np.float32) - cu
        v = np.arange(height, dtype=np.float32)[:, None] - cv
        r = np.sqrt(u * u + v * v) / radius
        mu = np.sqrt(np.clip(1.0 - r * r, 0.0, 1.0))  # cosine of the view angle on the sphere
        haze = 0.25 * np.exp(-np.abs(r - 1.0) * radius / (0.01 * width))
        img = img * (0.35 + 0.65 * np.sqrt(mu)) * (r < 1.0) + 255.0 * view.gain * haze
    return img


def _face_shading(
    scene: Scene, normals_cam: np.ndarray, centroids: np.ndarray, materials: np.ndarray
) -> np.ndarray:
    """Flat Lambert + Blinn-Phong intensity (DN) of each face; ambient keeps every lit face > 0."""
    sun = scene.sun
    lambert = np.maximum(normals_cam @ sun, 0.0)
    to_camera = -centroids / np.linalg.norm(centroids, axis=1, keepdims=True)
    half = to_camera + sun
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    spec = np.where(lambert > 0, np.maximum(np.sum(normals_cam * half, axis=1), 0.0), 0.0)
    spec = _SPECULAR[materials] * spec ** _SHININESS[materials]
    diffuse = _ALBEDO[materials] * (AMBIENT + (1 - AMBIENT) * lambert)
    return np.clip(255.0 * scene.exposure * (diffuse + spec), 1.0, 255.0)


_SHIFT = 4  # fractional bits of OpenCV drawing coordinates


def _fixed_point(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * (1 << _SHIFT)).astype(np.int32)


def _draw_solar_cells(
    canvas: np.ndarray, corners_cam: np.ndarray, value: float, K_sub: np.ndarray, offset: np.ndarray
) -> None:
    """Dark gaps between the panel's cells, as lines across the panel face.

    Gaps narrower than a sub-pixel are drawn one sub-pixel wide but only partly darkened,
    so the mean brightness of a distant panel stays right.
    """
    c0, c1, c2, c3 = corners_cam
    depth = float(np.mean(corners_cam[:, 2]))
    width_sub = K_sub[0, 0] * SOLAR_GAP_M / depth
    darkness = (1 - _SOLAR_GAP_DARKNESS) * min(width_sub, 1.0)
    gap_value = max(1.0, value * (1 - darkness))
    thickness = max(1, int(round(width_sub)))
    s = np.arange(1, SOLAR_CELLS)[:, None] / SOLAR_CELLS
    starts = np.vstack([c0 + s * (c1 - c0), c0 + s * (c3 - c0)])
    ends = np.vstack([c3 + s * (c2 - c3), c1 + s * (c2 - c1)])
    a = _fixed_point(camera_to_pixels_np(starts, K_sub) - offset)
    b = _fixed_point(camera_to_pixels_np(ends, K_sub) - offset)
    for p, r in zip(a, b):
        cv2.line(canvas, tuple(p), tuple(r), gap_value, thickness, cv2.LINE_8, _SHIFT)


def render_satellite(
    scene: Scene, camera: Camera, mesh: Mesh = TANGO_MESH
) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """The satellite's premultiplied radiance and coverage on its bounding box.

    Returns ``(radiance, coverage, x0, y0)``, float32 arrays of the box whose top-left
    output pixel is ``(x0, y0)``, or ``None`` when the satellite is entirely out of frame.
    The sub-pixel grid maps output pixel centres as ``u_sub = k (u - x0 + 0.5) - 0.5``,
    which ``cv2.INTER_AREA`` (a k x k box average) inverts exactly.
    """
    R = quat_to_rotmat_np(scene.q)
    P = mesh.vertices @ R.T + scene.t
    K = np.asarray(camera.K)
    uv = camera_to_pixels_np(P, K)
    x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + 2, camera.width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + 2, camera.height)
    if x1 <= x0 or y1 <= y0:
        return None
    k = SUPERSAMPLE
    K_sub = K.copy()
    K_sub[:2] *= k
    K_sub[:2, 2] += (k - 1) / 2  # so that u_sub = k (u + 0.5) - 0.5
    offset = k * np.array([x0, y0], dtype=np.float64)
    sub_uv = camera_to_pixels_np(P, K_sub) - offset

    normals_cam = mesh.normals @ R.T
    first_vertex = P[[f[0] for f in mesh.faces]]
    facing = np.sum(normals_cam * first_vertex, axis=1) < 0
    centroids = np.array([P[list(f)].mean(axis=0) for f in mesh.faces])
    shade = _face_shading(scene, normals_cam, centroids, mesh.materials)

    canvas = np.zeros((k * (y1 - y0), k * (x1 - x0)), np.uint8)
    camera_in_body = -R.T @ scene.t
    for part in mesh.part_order(camera_in_body):
        for f in np.flatnonzero((mesh.parts == part) & facing):
            face = list(mesh.faces[f])
            value = float(shade[f])
            cv2.fillConvexPoly(canvas, _fixed_point(sub_uv[face]), value, cv2.LINE_8, _SHIFT)
            if mesh.materials[f] == MATERIAL_SOLAR:
                _draw_solar_cells(canvas, P[face], value, K_sub, offset)

    size = (x1 - x0, y1 - y0)
    radiance = cv2.resize(canvas.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    coverage = cv2.resize((canvas > 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return radiance, coverage, int(x0), int(y0)


def _finish(img: np.ndarray, scene: Scene) -> np.ndarray:
    """Optics blur, shot + read noise, 8-bit quantisation."""
    img = cv2.GaussianBlur(img, (0, 0), scene.blur_sigma)
    rng = np.random.default_rng(scene.noise_seed)
    sigma = np.sqrt(scene.read_noise**2 + SHOT_NOISE_DN_PER_DN * img)
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


class SyntheticGenerator:
    """Scenes and images of one synthetic set (seed, scale, number of training images).

    Building it is the per-set cost (Earth textures, close-up attitudes); after that
    ``scene`` and ``render`` cost a few milliseconds per image.
    """

    def __init__(self, seed: int, scale: float, n_train: int):
        self.seed = seed
        self.camera = Camera.speed().scaled(scale)
        self.scale = scale
        size = _earth_texture_size(self.camera)
        self._earth = [
            earth_texture(np.random.default_rng([seed, _STREAM_EARTH, i]), size) for i in range(N_EARTH_TEXTURES)
        ]
        self._closeups = dict(zip(closeup_indices(n_train), closeup_attitudes(seed)))

    def scene(self, split: str, index: int) -> Scene:
        """The scene of image ``index`` of ``split``, from that image's own random stream."""
        rng = np.random.default_rng([self.seed, SPLIT_IDS[split], index])
        closeup = split == "train" and index in self._closeups
        if closeup:
            q = self._closeups[index]
            distance = rng.uniform(*CLOSEUP_DISTANCE_RANGE_M)
        else:
            q = random_quaternion(rng)
            distance = math.exp(rng.uniform(*np.log(DISTANCE_RANGE_M)))
        t = self._place(rng, q, distance, framing=1.0 if closeup else FRAMING, closeup=closeup)
        sun = rng.standard_normal(3) - [0.0, 0.0, SUN_TOWARD_CAMERA_BIAS]
        earth = None
        if rng.random() >= SPACE_PROBABILITY:
            earth = sample_earth_view(rng, self.camera, self._earth[0].shape[0])
        return Scene(
            q=q,
            t=t,
            sun=sun / np.linalg.norm(sun),
            exposure=rng.uniform(*EXPOSURE_RANGE),
            earth=earth,
            blur_sigma=self.scale * rng.uniform(*BLUR_SIGMA_FULL_RES_PX),
            read_noise=rng.uniform(*READ_NOISE_DN),
            noise_seed=int(rng.integers(2**63)),
        )

    def _place(
        self, rng: np.random.Generator, q: np.ndarray, distance: float, framing: float, closeup: bool
    ) -> np.ndarray:
        """Translation putting the model centre at ``distance`` on a random ray, such that
        ``framing`` times its (perspective-conservative) bounding radius stays in frame."""
        K = np.asarray(self.camera.K)
        radius_px = K[0, 0] * _MODEL_RADIUS / (distance - _MODEL_RADIUS)
        half = np.array([self.camera.width, self.camera.height]) / 2
        slack = np.maximum(half - 0.5 - framing * radius_px, 0.0)
        if closeup:
            slack *= 0.5  # keep the close-ups off the border, as a hand-picked image would be
        uv = half - 0.5 + rng.uniform(-slack, slack)
        ray = np.linalg.solve(K, [uv[0], uv[1], 1.0])
        return distance * ray / np.linalg.norm(ray) - quat_to_rotmat_np(q) @ _MODEL_CENTRE

    def render(self, scene: Scene) -> np.ndarray:
        """The (H, W) uint8 image of a scene."""
        width, height = self.camera.width, self.camera.height
        if scene.earth is None:
            img = np.zeros((height, width), np.float32)
        else:
            img = render_earth(scene.earth, self._earth, width, height)
        sat = render_satellite(scene, self.camera)
        if sat is not None:
            radiance, coverage, x0, y0 = sat
            box = img[y0 : y0 + radiance.shape[0], x0 : x0 + radiance.shape[1]]
            box *= 1.0 - coverage
            box += radiance
        return _finish(img, scene)


def simulate_clicks(
    uv: np.ndarray, width: int, height: int, sigma_px: float, rng: np.random.Generator
) -> list[list[float] | None]:
    """A hand annotation of exact points ``uv`` (n, 2): Gaussian click noise, kept on the
    image, and None for points off the image (nobody can click them)."""
    visible = in_frame(uv, width, height)
    noisy = uv + sigma_px * rng.standard_normal(uv.shape)
    noisy = np.clip(noisy, -0.5, np.array([width, height]) - 0.5 - 1e-6)
    return [[float(u), float(v)] if ok else None for (u, v), ok in zip(noisy, visible)]


def select_annotation_images(labels: list[dict], camera: Camera, k: int = N_ANNOTATED) -> list[int]:
    """Indices of ``k`` labelled images to annotate by hand, chosen as the paper did: close-ups
    with every landmark in frame, then greedily the most diverse viewing directions among the
    ``3 k`` closest such images (sorted)."""
    margin = 0.02 * min(camera.width, camera.height)
    lo = np.array([margin, margin])
    hi = np.array([camera.width - 1 - margin, camera.height - 1 - margin])
    candidates = []
    for i, entry in enumerate(labels):
        q, t = np.array(entry["q_vbs2tango"]), np.array(entry["r_Vo2To_vbs_true"])
        uv = project_np(q, t, TANGO_LANDMARKS, camera.K)
        if np.all((uv >= lo) & (uv <= hi)):
            candidates.append((float(np.linalg.norm(t)), i))
    if len(candidates) < k:
        raise JaxposeInputError(
            f"only {len(candidates)} training images show all landmarks in frame; need {k} to annotate"
        )
    candidates.sort()
    # The 3 k closest, but not much farther than the k-th: in a small set, "closest" alone
    # would admit distant views.
    limit = CLOSEUP_POOL_DISTANCE_RATIO * candidates[k - 1][0]
    pool = [i for d, i in candidates[: 3 * k] if d <= limit]
    views = []
    for i in pool:
        q, t = np.array(labels[i]["q_vbs2tango"]), np.array(labels[i]["r_Vo2To_vbs_true"])
        views.append(-quat_to_rotmat_np(q).T @ t / np.linalg.norm(t))
    return sorted(pool[j] for j in _farthest_views(np.array(views), k))


def _encode_jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("OpenCV failed to encode a JPEG")
    return buf.tobytes()


def _label(filename: str, scene: Scene) -> dict:
    return {
        "filename": filename,
        "q_vbs2tango": [float(x) for x in scene.q],
        "r_Vo2To_vbs_true": [float(x) for x in scene.t],
    }


def _check_or_write_meta(out: Path, meta: dict) -> None:
    """Refuse to mix sets: an existing set must have been made with the same arguments."""
    path = out / SYNTHETIC_META
    if not path.exists():
        if (out / "images").exists() and any((out / "images").rglob("*.jpg")):
            raise JaxposeInputError(f"{out}: holds images but no {SYNTHETIC_META}; refusing to mix sets")
        atomic_write_json(path, meta)
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise JaxposeInputError(f"{path}: unreadable ({e}); delete the folder or choose another --out") from e
    for key in _ARGUMENT_KEYS:
        if old.get(key) != meta[key]:
            raise JaxposeInputError(
                f"{out}: holds a synthetic set made with {key}={old.get(key)!r}, not {meta[key]!r}; "
                "use the same arguments to resume, or another --out"
            )


def _split_sizes(n: int, test_fraction: float) -> tuple[int, int]:
    if not 0.0 <= test_fraction < 1.0:
        raise JaxposeInputError(f"test_fraction must be in [0, 1), got {test_fraction}")
    n_test = int(round(n * test_fraction))
    n_train = n - n_test
    if n_train < N_ANNOTATED:
        raise JaxposeInputError(f"n={n} leaves {n_train} training images; need at least {N_ANNOTATED}")
    return n_train, n_test


# One generator per worker process, built once by the pool's initializer.
_WORKER_GENERATOR: SyntheticGenerator | None = None


def _init_worker(seed: int, scale: float, n_train: int) -> None:
    global _WORKER_GENERATOR
    cv2.setNumThreads(1)  # the processes are the parallelism
    _WORKER_GENERATOR = SyntheticGenerator(seed, scale, n_train)


def _render_jpeg(scene: Scene) -> bytes:
    return _encode_jpeg(_WORKER_GENERATOR.render(scene))


def _write_split(
    gen: SyntheticGenerator, folder: Path, split: str, first_number: int, count: int, bar: tqdm, pool
) -> tuple[list[dict], int]:
    """Labels of one split, rendering only the images not on disk yet (same seed, same image),
    in ``pool``'s processes when one is given; the images are written here, in order."""
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob(".*.tmp.jpg"):  # left by a killed run
        stale.unlink()
    labels, missing = [], []
    for index in range(count):
        filename = f"img{first_number + index:06d}.jpg"
        scene = gen.scene(split, index)
        labels.append(_label(filename, scene))
        if (folder / filename).exists():
            bar.update()
        else:
            missing.append((filename, scene))
    scenes = [scene for _, scene in missing]
    if pool is None:
        jpegs = (_encode_jpeg(gen.render(scene)) for scene in scenes)
    else:
        jpegs = pool.imap(_render_jpeg, scenes, chunksize=8)
    for (filename, _), jpg in zip(missing, jpegs):
        atomic_write(folder / filename, lambda tmp: tmp.write_bytes(jpg))
        bar.update()
    return labels, len(missing)


def write_dataset(
    out: str | Path,
    n: int = 1200,
    seed: int = 0,
    scale: float = 0.25,
    test_fraction: float = 0.2,
    click_sigma_px: float = 1.0,
    progress: bool = True,
    workers: int = 0,
) -> dict:
    """Generate (or finish generating) a synthetic set in the SPEED layout at ``out``.

    ``click_sigma_px`` is the hand-click noise of ``landmarks_2d.json`` in full-resolution
    (1920 x 1200) pixels, like a person annotating real SPEED images. ``workers``: rendering
    processes (0: one per CPU core for sets of at least ``AUTO_WORKERS_MIN_IMAGES``, else 1;
    1: in this process); every image is the same either way.

    Returns a summary: n_train, n_test, n_rendered (images not already on disk),
    images_per_s (of those), out.
    """
    if not 0.0 < scale <= 1.0:
        raise JaxposeInputError(f"scale must be in (0, 1], got {scale}")
    if seed < 0 or click_sigma_px < 0:
        raise JaxposeInputError(f"seed and click sigma must be >= 0, got {seed} and {click_sigma_px}")
    if workers < 0:
        raise JaxposeInputError(f"workers must be >= 0 (0: one per CPU core), got {workers}")
    n_train, n_test = _split_sizes(n, test_fraction)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_or_write_meta(
        out,
        {
            "generator_version": GENERATOR_VERSION,
            "seed": seed,
            "scale": scale,
            "n": n,
            "test_fraction": test_fraction,
            "click_sigma_px": click_sigma_px,
            "n_train": n_train,
            "n_test": n_test,
            "landmark_names": list(LANDMARK_NAMES),
            "landmarks_m": TANGO_LANDMARKS.tolist(),
        },
    )
    gen = SyntheticGenerator(seed, scale, n_train)
    start = time.perf_counter()
    if workers == 0:  # a pool costs a second or two to start: worth it for large sets only
        workers = (os.cpu_count() or 1) if n >= AUTO_WORKERS_MIN_IMAGES else 1
    # Forked workers would inherit whatever threads the caller runs (JAX's among them).
    pool = None if workers == 1 else multiprocessing.get_context("spawn").Pool(
        workers, initializer=_init_worker, initargs=(seed, scale, n_train)
    )
    try:
        with tqdm(total=n, desc="synthetic", unit="img", disable=not progress) as bar:
            train, rendered_train = _write_split(gen, out / "images" / "train", "train", 1, n_train, bar, pool)
            test, rendered_test = _write_split(gen, out / "images" / "test", "test", n_train + 1, n_test, bar, pool)
    finally:
        if pool is not None:
            pool.terminate()
    elapsed = time.perf_counter() - start
    rendered = rendered_train + rendered_test

    # The camera first: a folder with labels but no camera.json reads as SPEED's full-size
    # camera; the annotations last, the mark of a whole set (SYNTHETIC_LAST_FILE).
    atomic_write_json(out / "camera.json", gen.camera.to_json(pixel_pitch_m=SPEED_PIXEL_PITCH_M / scale))
    atomic_write_json(out / "train.json", train)
    atomic_write_json(out / "test.json", [{"filename": e["filename"]} for e in test])
    atomic_write_json(out / "test_labels.json", test)
    # The paper's annotators clicked full-resolution SPEED images; a click of sigma px there
    # is sigma * scale px on the stored (downscaled) images.
    atomic_write_json(out / SYNTHETIC_LAST_FILE, _annotations(train, gen.camera, seed, click_sigma_px * scale))
    return {
        "n_train": n_train,
        "n_test": n_test,
        "n_rendered": rendered,
        "images_per_s": rendered / elapsed if rendered else 0.0,
        "out": str(out),
    }


def _annotations(train: list[dict], camera: Camera, seed: int, click_sigma_px: float) -> dict:
    """The ``landmarks_2d.json`` content: simulated clicks on the chosen close-ups."""
    rng = np.random.default_rng([seed, _STREAM_CLICKS])
    annotations = []
    for i in select_annotation_images(train, camera):
        entry = train[i]
        uv = project_np(np.array(entry["q_vbs2tango"]), np.array(entry["r_Vo2To_vbs_true"]), TANGO_LANDMARKS, camera.K)
        points = simulate_clicks(uv, camera.width, camera.height, click_sigma_px, rng)
        annotations.append({"filename": entry["filename"], "points": points})
    return {
        "landmark_names": list(LANDMARK_NAMES),
        "image_size": [camera.width, camera.height],
        "annotations": annotations,
    }
