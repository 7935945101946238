"""Heatmap targets, the eq. (2) and spatial-softmax losses and the sub-pixel decoders."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.data.crops import apply_affine, crop_affine
from jaxpose.heatmaps import (
    argmax_quarter,
    coordinate_l1,
    dark,
    decode_to_image,
    gaussian_heatmaps,
    heatmap_loss,
    heatmap_mse,
    input_to_heatmap,
    make_decoder,
    output_maps,
    peak_candidates,
    soft_argmax,
    softmax_kl,
    softmax_maps,
)

SIDE = 64


@pytest.fixture(scope="module")
def peaks():
    """Random sub-pixel centres away from the border, and their Gaussian maps for sigma 1 and 2."""
    c = jnp.asarray(np.random.default_rng(0).uniform(12, SIDE - 13, (2, 20, 2)))
    return c, {s: gaussian_heatmaps(c, SIDE, SIDE, s) for s in (1.0, 2.0)}


def test_target_is_a_unit_gaussian_at_the_subpixel_centre():
    c = jnp.array([[[10.3, 20.8]]])
    h = gaussian_heatmaps(c, 32, 40, 2.0)
    assert h.shape == (1, 32, 40, 1)
    y, x = np.mgrid[:32, :40]
    expected = np.exp(-((x - 10.3) ** 2 + (y - 20.8) ** 2) / 8.0)
    np.testing.assert_allclose(h[0, :, :, 0], expected, rtol=1e-12)


@pytest.mark.parametrize("sigma", [1.0, 2.0])
@pytest.mark.parametrize(
    "decode, tol",
    [
        (lambda h, s: soft_argmax(h), 0.05),
        (lambda h, s: soft_argmax(h, 1.0, radius=int(3 * s)), 0.05),
        (lambda h, s: dark(h), 0.05),
        (lambda h, s: dark(h, blur_sigma=s), 0.05),
        (lambda h, s: argmax_quarter(h), 0.25),
    ],
    ids=["soft_argmax", "soft_argmax_window", "dark", "dark_blur", "argmax_quarter"],
)
def test_decoders_recover_subpixel_peaks(peaks, sigma, decode, tol):
    c, maps = peaks
    err = np.abs(np.asarray(decode(maps[sigma], sigma) - c))
    assert err.max() < tol
    # Not trivially exact: the integer argmax alone misses by up to 0.5 px.
    assert np.abs(np.round(np.asarray(c)) - np.asarray(c)).max() > 0.4


def test_windowed_soft_argmax_ignores_background_the_global_one_does_not(peaks):
    c, maps = peaks
    clutter = maps[2.0] + 0.05 * jnp.asarray(np.random.default_rng(1).uniform(size=maps[2.0].shape))
    err_global = np.abs(np.asarray(soft_argmax(clutter) - c)).max()
    err_window = np.abs(np.asarray(soft_argmax(clutter, radius=6) - c)).max()
    assert err_window < 0.15 < err_global


def test_soft_argmax_gradient_is_finite_with_negative_pixels():
    h = gaussian_heatmaps(jnp.array([[[20.4, 30.2]]]), SIDE, SIDE, 2.0) - 0.01
    g = jax.grad(lambda h: soft_argmax(h, 2.0, radius=6).sum())(h)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).max() > 0


@pytest.mark.parametrize("name", ["soft_argmax", "soft_argmax_window", "argmax_quarter", "dark"])
def test_decode_to_image_maps_back_through_the_crop(name):
    # Landmarks in a 480x300 image, a rotated crop of 64 px and 1/4-resolution heatmaps.
    uv = jnp.asarray(np.random.default_rng(2).uniform([200, 120], [260, 170], (1, 6, 2)))
    A = jnp.asarray(crop_affine(np.array([190.0, 110.0, 270.0, 180.0]), SIDE, 1.25, rotation_deg=25.0))[None]
    hm = gaussian_heatmaps(input_to_heatmap(apply_affine(A, uv), 4.0), 16, 16, 1.0)
    got, conf = jax.jit(functools.partial(decode_to_image, make_decoder(name, radius=3)), static_argnums=2)(hm, A, SIDE)
    # One heatmap pixel is 4 window pixels = 4 * 80 * 1.25 / 64 = 6.25 image pixels.
    tol = {"argmax_quarter": 0.25, "soft_argmax": 0.05, "soft_argmax_window": 0.05, "dark": 0.05}[name] * 6.25
    assert np.abs(np.asarray(got - uv)).max() < tol
    np.testing.assert_allclose(conf, hm.max(axis=(1, 2)))


def test_unknown_decoder_names_the_valid_ones():
    with pytest.raises(ValueError, match="argmax_quarter"):
        make_decoder("argmax")


def test_loss_is_eq2_visibility_weighted():
    rng = np.random.default_rng(3)
    pred, target = (jnp.asarray(rng.normal(size=(2, 8, 8, 3))) for _ in range(2))
    v = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    per = np.mean((np.asarray(pred) - np.asarray(target)) ** 2, axis=(1, 2))
    expected = np.mean(np.sum(np.asarray(v) * per, axis=1) / 3)
    assert float(heatmap_mse(pred, target, v)) == pytest.approx(expected, rel=1e-12)
    assert float(heatmap_mse(target, target, v)) == 0.0
    # An invisible landmark's map does not matter.
    assert float(heatmap_mse(pred.at[1, :, :, 0].set(9.0), target, v)) == pytest.approx(expected, rel=1e-12)


def test_coordinate_term_is_the_weighted_mean_l1():
    pred = jnp.array([[[1.0, 2.0], [5.0, 5.0]], [[0.0, 0.0], [3.0, -1.0]]])
    target = jnp.zeros_like(pred)
    v = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    assert float(coordinate_l1(pred, target, v)) == pytest.approx((3.0 + 4.0) / 2)
    assert float(coordinate_l1(pred, target, jnp.zeros_like(v))) == 0.0


def test_coordinate_term_through_soft_argmax_pulls_the_mass_toward_the_target(peaks):
    # A map whose blob sits 2 px right of the target: the gradient step moves the decoded x left.
    c, maps = peaks
    target = c[:1, :4]
    h = gaussian_heatmaps(target + jnp.array([2.0, 0.0]), SIDE, SIDE, 2.0)
    v = jnp.ones(target.shape[:2])

    def loss(h):
        return coordinate_l1(soft_argmax(h, radius=6), target, v)

    g = jax.grad(loss)(h)
    stepped = soft_argmax(h - 1e-2 * g / jnp.abs(g).max(), radius=6)
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(stepped[..., 0] - soft_argmax(h, radius=6)[..., 0]) < 0)


def _log_gaussian(c, sigma):
    """log of gaussian_heatmaps, finite where the map itself underflows to 0."""
    y, x = jnp.mgrid[:SIDE, :SIDE]
    d2 = (x[None, :, :, None] - c[:, None, None, :, 0]) ** 2 + (y[None, :, :, None] - c[:, None, None, :, 1]) ** 2
    return -d2 / (2 * sigma**2)


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_softmax_kl_is_zero_at_the_target_and_positive_elsewhere(peaks, sigma):
    c, maps = peaks
    target = maps[sigma]
    v = jnp.ones(c.shape[:2])
    # Logits equal to log target (+ any constant per map) put the softmax on the target.
    assert abs(float(softmax_kl(_log_gaussian(c, sigma) + 3.0, target, v))) < 1e-10
    assert float(softmax_kl(_log_gaussian(c + 1.0, sigma), target, v)) > 0.1


def test_softmax_kl_weights_landmarks_and_ignores_the_invisible():
    rng = np.random.default_rng(5)
    logits = jnp.asarray(rng.normal(size=(2, 8, 8, 3)))
    target = gaussian_heatmaps(jnp.asarray(rng.uniform(2, 5, (2, 3, 2))), 8, 8, 1.0)
    v = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t = np.asarray(target) / np.asarray(target).sum(axis=(1, 2), keepdims=True)
    flat = np.asarray(logits).reshape(2, 64, 3)
    logq = (flat - np.log(np.exp(flat).sum(axis=1, keepdims=True))).reshape(2, 8, 8, 3)
    kl = np.sum(t * (np.log(t) - logq), axis=(1, 2))
    assert float(softmax_kl(logits, target, v)) == pytest.approx(float((kl * np.asarray(v)).sum() / 3), rel=1e-10)
    assert float(softmax_kl(logits.at[1, :, :, 0].set(9.0), target, v)) == pytest.approx(float(softmax_kl(logits, target, v)))
    assert float(softmax_kl(logits, target, jnp.zeros_like(v))) == 0.0


def test_softmax_kl_gradient_is_finite_where_the_target_underflows():
    # float32: exp(-d^2 / 2 sigma^2) is exactly 0 far from the centre, so t log t needs care.
    target = gaussian_heatmaps(jnp.array([[[2.0, 2.0]]], jnp.float32), 64, 64, 1.0)
    assert float(target.min()) == 0.0
    logits = jnp.zeros((1, 64, 64, 1), jnp.float32)
    value, g = jax.value_and_grad(softmax_kl)(logits, target, jnp.ones((1, 1), jnp.float32))
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(g)))
    # Plain gradient descent on the logits moves the softmax's mode onto the landmark.
    assert tuple(np.unravel_index(np.argmin(np.asarray(g)[0, :, :, 0]), (64, 64))) == (2, 2)


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_softmax_maps_peak_near_one_and_decode_like_the_targets(peaks, sigma):
    c, maps = peaks
    out = softmax_maps(_log_gaussian(c, sigma) - 7.0, sigma)
    np.testing.assert_allclose(np.asarray(out.max(axis=(1, 2))), 1.0, atol=0.2)
    assert np.abs(np.asarray(soft_argmax(out, radius=int(3 * sigma)) - c)).max() < 0.05
    assert output_maps(out, "mse", sigma) is out
    with pytest.raises(ValueError, match="softmax_kl"):
        output_maps(out, "l2", sigma)
    v = jnp.ones(c.shape[:2])
    assert float(heatmap_loss("softmax_kl", out, maps[sigma], v)) == float(softmax_kl(out, maps[sigma], v))
    assert float(heatmap_loss("mse", out, maps[sigma], v)) == float(heatmap_mse(out, maps[sigma], v))
    with pytest.raises(ValueError, match="mse"):
        heatmap_loss("l2", out, maps[sigma], v)


def _two_peaks(second: float):
    centres = jnp.array([[[12.3, 20.6], [40.2, 30.7]]])  # one map, two blobs
    blobs = gaussian_heatmaps(centres, 48, 64, 1.5)
    return blobs[..., :1] + second * blobs[..., 1:], centres[0]


@pytest.mark.parametrize("decoder", ["soft_argmax_window", "dark"])
def test_peak_candidates_give_the_decoders_point_then_the_lesser_peaks(decoder):
    maps, centres = _two_peaks(0.3)
    decode = make_decoder(decoder, radius=3)
    # Jitted, as the nets' prediction functions call it (op by op: ~140 compilations).
    candidates = jax.jit(peak_candidates, static_argnums=(1, 2, 3, 4))
    uv, conf = candidates(maps, decode, 3, 3, 0.1)
    assert uv.shape == (1, 1, 3, 2) and conf.shape == (1, 1, 3)
    np.testing.assert_array_equal(uv[0, 0, 0], jax.jit(decode)(maps)[0, 0])
    np.testing.assert_allclose(uv[0, 0, 1], centres[1], atol=0.05)  # the 2-sigma window truncates the tails
    # Confidences are the peaks' pixel values (the blobs' sub-pixel centres lower them a little).
    assert conf[0, 0, 0] == maps.max() and 0.25 < conf[0, 0, 1] < 0.3
    # No third peak: NaN, confidence 0.
    assert np.all(np.isnan(uv[0, 0, 2])) and conf[0, 0, 2] == 0.0
    # A peak under min_ratio of the top is no candidate.
    uv, conf = candidates(_two_peaks(0.05)[0], decode, 2, 3, 0.1)
    assert np.all(np.isnan(uv[0, 0, 1])) and conf[0, 0, 1] == 0.0
