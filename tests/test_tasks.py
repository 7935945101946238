"""The landmark task's loss terms and the re-crop prediction passes."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.config import Config, DataConfig
from jaxpose.data import open_split
from jaxpose.data.synthetic import write_dataset
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.heatmaps import coordinate_l1, gaussian_heatmaps, heatmap_mse, input_to_heatmap, soft_argmax
from jaxpose.landmarks import landmark_boxes
from jaxpose.models import init_variables
from jaxpose.train.config import HeatmapConfig, ModelConfig, TrainConfig
from jaxpose.train.tasks import ground_truth, landmark_task, predict_all, predict_landmarks

TINY = ModelConfig(width=8, stage1_planes=8, stage1_blocks=1, stage_modules=(1,), stage_blocks=(1,), head="quarter")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, n=10, seed=1, scale=0.1, test_fraction=0.0, progress=False)
    cfg = Config(
        data=DataConfig(root=str(root)),
        model=TINY,
        heatmaps=HeatmapConfig(input_size=64, sigma=1.5, decoder="soft_argmax_window", radius=4),
        train=TrainConfig(batch_size=4, workers=1),
    )
    ds = open_split(root, "train")
    return cfg, ds, ground_truth(ds, TANGO_LANDMARKS, cfg.landmarks.margin)


def _with_heatmaps(cfg: Config, **changes) -> Config:
    return dataclasses.replace(cfg, heatmaps=dataclasses.replace(cfg.heatmaps, **changes))


def test_coordinate_weight_needs_a_differentiable_decoder(tiny):
    cfg, ds, truth = tiny
    bad = _with_heatmaps(cfg, coord_weight=0.01, decoder="argmax_quarter")
    with pytest.raises(JaxposeInputError, match="coord_weight.*argmax_quarter"):
        landmark_task(ds, TANGO_LANDMARKS, bad, truth)


def test_coordinate_weight_adds_the_l1_of_the_decoded_points(tiny):
    cfg, ds, truth = tiny
    rng = np.random.default_rng(0)
    out = jnp.asarray(rng.uniform(0, 1, (2, 16, 16, len(TANGO_LANDMARKS))))
    batch = {
        "uv": jnp.asarray(rng.uniform(5, 58, (2, len(TANGO_LANDMARKS), 2))),
        "weight": jnp.asarray(rng.integers(0, 2, (2, len(TANGO_LANDMARKS))), jnp.float64),
        "valid": jnp.ones(2),
    }
    plain = landmark_task(ds, TANGO_LANDMARKS, cfg, truth).loss(out, batch)
    mixed = landmark_task(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, coord_weight=0.5), truth).loss(out, batch)
    centres = input_to_heatmap(batch["uv"], 4.0)
    target = gaussian_heatmaps(centres, 16, 16, cfg.heatmaps.sigma)
    assert float(plain) == pytest.approx(float(heatmap_mse(out, target, batch["weight"])), rel=1e-12)
    extra = coordinate_l1(soft_argmax(out, radius=cfg.heatmaps.radius), centres, batch["weight"])
    assert float(mixed - plain) == pytest.approx(0.5 * float(extra), rel=1e-9)
    assert float(extra) > 0


def test_recrop_predicts_again_around_the_box_of_the_previous_landmarks(tiny):
    cfg, ds, truth = tiny
    recrop = 1  # covers the first pass too
    cfg = _with_heatmaps(cfg, recrop=recrop)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    # Shifted boxes, as from a detector: the untrained net's points differ from them.
    boxes = truth.boxes + np.array([6.0, -4.0, 6.0, -4.0])
    uv, conf, valid = predict_landmarks(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes)
    expected_boxes = boxes
    for _ in range(1 + recrop):
        passed = landmark_task(ds, TANGO_LANDMARKS, cfg, truth, boxes=expected_boxes)
        expected = predict_all(passed, cfg, variables, idx, 4, 1)
        expected_boxes = np.asarray(landmark_boxes(jnp.asarray(expected[0]), ds.camera, cfg.landmarks.margin))
    np.testing.assert_allclose(uv, expected[0], atol=1e-6)
    np.testing.assert_allclose(conf, expected[1], atol=1e-6)
    assert valid.all() and np.all(np.isfinite(uv))
