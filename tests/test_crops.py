"""Square crop affines: round trip, agreement with the warp, augmentation ranges."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.data.crops import (
    apply_affine,
    colour_jitter,
    invert_affine,
    jittered_affine,
    sample_jitter,
    crop_affine,
    warp_crop,
)
from jaxpose.train.config import AugmentConfig

BOX = np.array([100.0, 50.0, 180.0, 110.0])  # 80 x 60


def test_affine_round_trip_numpy_and_jax():
    A = crop_affine(BOX, 64, 1.25, scale=0.9, rotation_deg=37.0, shift=(3.0, -2.0))
    uv = np.random.default_rng(0).uniform(0, 300, (5, 2))
    np.testing.assert_allclose(apply_affine(invert_affine(A), apply_affine(A, uv)), uv, atol=1e-9)
    Aj = jnp.asarray(A)[None]
    back = apply_affine(invert_affine(Aj), apply_affine(Aj, jnp.asarray(uv)[None]))
    np.testing.assert_allclose(back[0], uv, atol=1e-9)


def test_square_covers_the_box_with_margin():
    A = crop_affine(BOX, 64, 1.25)
    corners = apply_affine(A, np.array([[100.0, 50.0], [180.0, 110.0], [140.0, 80.0]]))
    # The larger side (80 px) spans 64 / 1.25 window pixels; the centre is the window centre.
    np.testing.assert_allclose(corners[1, 0] - corners[0, 0], 64 / 1.25)
    np.testing.assert_allclose(corners[1, 1] - corners[0, 1], 60 * 64 / 1.25 / 80)
    np.testing.assert_allclose(corners[2], [31.5, 31.5])
    # The square's edges land on the window's outer pixel edges.
    np.testing.assert_allclose(apply_affine(A, np.array([[140.0 - 50.0, 80.0 - 50.0]])), [[-0.5, -0.5]])


def test_warp_puts_image_content_where_the_affine_says():
    image = np.zeros((200, 300), np.uint8)
    image[118:123, 150:155] = 255  # a blob centred on pixel (152, 120)
    A = crop_affine(np.array([120.0, 90.0, 190.0, 150.0]), 64, 1.25, rotation_deg=30.0)
    crop = warp_crop(image, A, 64).astype(float)
    ys, xs = np.mgrid[:64, :64]
    centroid = np.array([(xs * crop).sum(), (ys * crop).sum()]) / crop.sum()
    np.testing.assert_allclose(centroid, apply_affine(A, np.array([[152.0, 120.0]]))[0], atol=0.05)


def test_jitter_follows_the_authors_distribution():
    cfg = AugmentConfig()
    rng = np.random.default_rng(0)
    draws = [sample_jitter(rng, cfg) for _ in range(2000)]
    scale = np.array([d.scale for d in draws])
    rot = np.array([d.rotation_deg for d in draws])
    assert scale.min() >= 0.75 and scale.max() <= 1.25 and scale.std() > 0.15
    assert np.abs(rot).max() <= 60.0
    assert np.mean(rot != 0) == pytest.approx(0.6, abs=0.04)
    A = jittered_affine(BOX, 64, 1.25, draws[0])
    assert A.shape == (2, 3) and np.all(np.isfinite(A))


def test_colour_jitter_is_seeded_and_keeps_range():
    x = jax.random.uniform(jax.random.key(0), (4, 16, 16, 1))
    a = colour_jitter(jax.random.key(1), x, 0.3, 0.3)
    b = colour_jitter(jax.random.key(1), x, 0.3, 0.3)
    np.testing.assert_array_equal(a, b)
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    assert not np.allclose(a, x)
    np.testing.assert_allclose(colour_jitter(jax.random.key(2), x, 0.0, 0.0), x, atol=1e-6)


@pytest.mark.parametrize("window", [(96, 64), (64, 96)])
def test_rectangular_window_holds_the_box_at_its_aspect(window):
    W, H = window
    A = crop_affine(BOX, window, 1.25)
    corners = apply_affine(A, np.array([[100.0, 50.0], [180.0, 110.0], [140.0, 80.0]]))
    np.testing.assert_allclose(corners[2], [(W - 1) / 2, (H - 1) / 2])
    # The box grown by the margin fits the window and touches it on the limiting side.
    span = (corners[1] - corners[0]) * 1.25
    assert np.all(span <= np.array([W, H]) + 1e-9)
    assert np.isclose(span[0], W) or np.isclose(span[1], H)
    np.testing.assert_allclose(span[0] / span[1], 80 / 60)  # no stretch


@pytest.mark.parametrize("shrink", [1.0, 0.5, 0.2])
def test_warp_antialiases_without_moving_content(shrink):
    # A thin bright line (1 px wide) and a blob; shrinking by 5x must keep the line's energy
    # (bilinear sampling alone hits or misses it) and the blob where the affine maps it.
    image = np.zeros((600, 960), np.uint8)
    image[:, 401] = 255
    image[300:311, 700:711] = 255  # centred on pixel (705, 305)
    A = crop_affine(np.array([-0.5, -0.5, 959.5, 599.5]), (int(960 * shrink), int(600 * shrink)), 1.0)
    crop = warp_crop(image, A, (int(960 * shrink), int(600 * shrink))).astype(float)
    line_x = apply_affine(A, np.array([[401.0, 300.0]]))[0, 0]
    cols = crop[:, int(line_x) - 2 : int(line_x) + 3]
    # Mass of the line per crop row, in units of a full-intensity 1-px line: the shrink factor.
    np.testing.assert_allclose(cols.sum(1).mean() / 255.0, shrink, rtol=0.1)
    ys, xs = np.mgrid[: crop.shape[0], : crop.shape[1]]
    right = xs > line_x + 5
    blob = crop * right
    centroid = np.array([(xs * blob).sum(), (ys * blob).sum()]) / blob.sum()
    np.testing.assert_allclose(centroid, apply_affine(A, np.array([[705.0, 305.0]]))[0], atol=0.1)
