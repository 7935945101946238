"""The single-object detector: output layout, ideal-output decoding and loss."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxpose.heatmaps import gaussian_heatmaps, input_to_heatmap
from jaxpose.models import DETECTOR_OUTPUTS, decode_boxes, detector_loss, hrnet_small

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
