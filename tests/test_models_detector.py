"""The single-object detector: output layout, ideal-output decoding and loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.errors import JaxposeInputError
from jaxpose.heatmaps import gaussian_heatmaps, input_to_heatmap
from jaxpose.models import DETECTOR_OUTPUTS, decode_box_candidates, decode_boxes, detector_loss, detector_maps, hrnet_small
from jaxpose.train.config import DetectorConfig

SIZE = 64
BOXES = jnp.array([[10.3, 20.7, 40.1, 35.2], [5.0, 6.0, 60.0, 58.0]])


def _ideal_output(boxes, sigma=2.0):
    stride = SIZE / 16
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    heat = gaussian_heatmaps(input_to_heatmap(centre, stride)[:, None], 16, 16, sigma)
    log_size = jnp.log((boxes[:, 2:] - boxes[:, :2]) / SIZE)
    return jnp.concatenate([heat, jnp.broadcast_to(log_size[:, None, None, :], (2, 16, 16, 2))], axis=-1)


def test_detector_output_layout():
    model = hrnet_small(n_out=DETECTOR_OUTPUTS, width=8)
    x = jnp.zeros((1, SIZE, SIZE, 1), jnp.float32)
    y = jax.eval_shape(lambda: model.init_with_output(jax.random.key(0), x)[0])
    assert y.shape == (1, 16, 16, 3)


def test_ideal_output_decodes_to_the_box_with_zero_loss():
    out = _ideal_output(BOXES)
    boxes, conf = decode_boxes(out, SIZE, radius=6)
    np.testing.assert_allclose(boxes, BOXES, atol=0.05)
    assert np.all(np.asarray(conf) > 0.8)
    assert float(detector_loss(out, BOXES, SIZE, 2.0, 1.0, jnp.ones(2))) < 1e-10
    assert float(detector_loss(out, BOXES + 3.0, SIZE, 2.0, 1.0, jnp.ones(2))) > 1e-3
    assert float(detector_loss(out, BOXES.at[1].add(3.0), SIZE, 2.0, 1.0, jnp.array([1.0, 0.0]))) < 1e-10


def test_sizes_decode_as_fractions_of_the_training_window():
    """The same maps from a window twice as wide (detector.test_windows): the centres land at
    twice the pixels, the sizes stay fractions of the training window's width."""
    out = _ideal_output(BOXES)
    np.testing.assert_array_equal(decode_boxes(out, SIZE, 6, size_unit=SIZE)[0], decode_boxes(out, SIZE, 6)[0])
    boxes, conf = decode_boxes(out, 2 * SIZE, radius=6, size_unit=SIZE)
    # Pixel centres: x in the first window is 2 x + 1/2 in the second.
    centre, size = (BOXES[:, :2] + BOXES[:, 2:]) + 0.5, BOXES[:, 2:] - BOXES[:, :2]
    np.testing.assert_allclose(boxes, jnp.concatenate([centre - size / 2, centre + size / 2], 1), atol=0.1)
    np.testing.assert_array_equal(conf, decode_boxes(out, SIZE, 6)[1])
    many, _ = decode_box_candidates(out, 2 * SIZE, radius=6, n=2, nms_radius=4, size_unit=SIZE)
    np.testing.assert_array_equal(many[:, 0], boxes)


def test_softmax_centre_loss_is_lowest_at_the_true_centre_and_decodes_there():
    # Logits whose spatial softmax x 2 pi sigma^2 is the Gaussian target: log of the target.
    ideal = _ideal_output(BOXES)
    logits = ideal.at[..., :1].set(jnp.log(jnp.maximum(ideal[..., :1], 1e-12)))
    best = detector_loss(logits, BOXES, SIZE, 2.0, 1.0, jnp.ones(2), loss="softmax_kl")
    moved = detector_loss(logits, BOXES + 6.0, SIZE, 2.0, 1.0, jnp.ones(2), loss="softmax_kl")
    assert float(best) < 1e-3 < float(moved)
    boxes, conf = decode_boxes(detector_maps(logits, "softmax_kl", 2.0), SIZE, radius=6)
    np.testing.assert_allclose(boxes, BOXES, atol=0.1)
    assert np.all(np.asarray(conf) > 0.8)
    # The MSE-trained maps are the raw output.
    np.testing.assert_array_equal(detector_maps(ideal, "mse", 2.0), ideal)


def test_rectangular_window_output_shape():
    model = hrnet_small(n_out=DETECTOR_OUTPUTS, width=8)
    x = jnp.zeros((1, 64, 96, 1), jnp.float32)
    y = jax.eval_shape(lambda: model.init_with_output(jax.random.key(0), x)[0])
    assert y.shape == (1, 16, 24, 3)


@pytest.mark.parametrize("field, value", [("input_size", 100), ("input_height", 48), ("input_height", 0),
                                          ("input_size", 256.0), ("input_height", "160"), ("input_size", True)])
def test_detector_window_must_be_a_multiple_of_32(field, value):
    with pytest.raises(JaxposeInputError, match=f"detector.{field} must be a positive multiple of 32"):
        DetectorConfig(**{field: value})
    assert DetectorConfig(input_size=256, input_height=160).window == (256, 160)


@pytest.mark.parametrize("background", [0.0, -0.3])
def test_box_candidates_decode_the_peaks_best_first(background):
    """Two satellites' worth of centre peaks (heights 1 and 0.6) on a 32 x 32 map, each with
    its own log size around it: box 0 is decode_boxes', box 1 the lesser peak's; a third
    box, with nothing left but the tails and the background (negative for an MSE-trained
    map), lies outside the first two peaks' discs."""
    size, hm = 128, 32
    stride = size / hm
    big, small = np.array([30.0, 40.0, 70.0, 80.0]), np.array([90.0, 10.0, 110.0, 30.0])
    heat = np.zeros((1, hm, hm))
    log_size = np.zeros((1, hm, hm, 2))
    peaks = []
    for box, height in ((big, 1.0), (small, 0.6)):
        c = input_to_heatmap(jnp.asarray(0.5 * (box[:2] + box[2:]))[None], stride)
        g = np.asarray(gaussian_heatmaps(c[:, None], hm, hm, 1.5))[..., 0]
        heat += height * g
        peaks.append(height * g.max())
        log_size[g[..., None].repeat(2, -1) > 0.05] = np.tile(np.log((box[2:] - box[:2]) / size), int((g > 0.05).sum()))
    out = jnp.asarray(np.concatenate([heat[..., None] + background, log_size], -1))
    boxes, conf = decode_box_candidates(out, size, radius=3, n=3, nms_radius=5)
    assert boxes.shape == (1, 3, 4) and conf.shape == (1, 3)
    top, top_conf = decode_boxes(out, size, radius=3)
    np.testing.assert_array_equal(boxes[:, 0], top)
    np.testing.assert_array_equal(conf[:, 0], top_conf)
    np.testing.assert_allclose(boxes[0, 0], big, atol=0.5)
    np.testing.assert_allclose(boxes[0, 1], small, atol=0.5)
    np.testing.assert_allclose(conf[0, :2], np.array(peaks) + background, atol=1e-3)
    third = 0.5 * (boxes[0, 2, :2] + boxes[0, 2, 2:])
    for box in (big, small):
        assert np.linalg.norm(third - 0.5 * (box[:2] + box[2:])) > (5 - 1) * stride  # outside the discs
    assert float(conf[0, 2]) < float(conf[0, 1])


@pytest.mark.parametrize("field, value", [("box_candidates", 0), ("box_candidates", 1.5), ("box_candidates", True),
                                          ("box_nms_radius", 0.0), ("box_nms_radius", float("inf")),
                                          ("box_switch_ratio", 0.9), ("box_switch_ratio", float("inf")),
                                          ("box_check_passes", 0), ("box_check_passes", 1.5), ("box_check_passes", True),
                                          ("test_windows", ((352, 220),)), ("test_windows", ((352,),)),
                                          ("test_windows", ((0, 224),)), ("test_windows", 352),
                                          ("test_windows", ((352, 224), (352, 224))), ("test_windows", ((512, 512),))])
def test_box_candidate_settings_are_checked(field, value):
    with pytest.raises(JaxposeInputError, match=f"detector.{field}"):
        DetectorConfig(**{field: value})


def test_the_detector_predicts_at_its_training_window_then_its_test_windows():
    det = DetectorConfig(input_size=256, input_height=160, box_candidates=3)
    assert det.prediction_windows == ((256, 160),) and det.n_boxes == 3
    det = DetectorConfig(input_size=256, input_height=160, box_candidates=3, test_windows=[[352, 224], [384, 224]])
    assert det.prediction_windows == ((256, 160), (352, 224), (384, 224)) and det.n_boxes == 9
