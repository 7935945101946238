"""The landmark task's loss terms and the re-crop prediction passes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.config import Config, DataConfig, load_config
from jaxpose.data import open_split
from jaxpose.data.synthetic import write_dataset
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.heatmaps import (
    coordinate_l1,
    decode_to_image,
    gaussian_heatmaps,
    heatmap_loss,
    heatmap_mse,
    input_to_heatmap,
    soft_argmax,
    softmax_kl,
    softmax_maps,
)
from jaxpose.landmarks import landmark_boxes
from jaxpose.models import decode_boxes, detector_maps, init_variables
from jaxpose.train.config import DetectorConfig, HeatmapConfig, ModelConfig, SamplingConfig, TrainConfig
from jaxpose.train.ensemble import stack_variables
from jaxpose.train.sampling import sampling_weights
from jaxpose.train.tasks import (
    choose_boxes,
    config_decoder,
    detector_boxes,
    detector_task,
    ground_truth,
    landmark_task,
    predict_all,
    predict_landmarks,
    predict_voters,
    mirrors,
    quarter_turns,
    to_input,
    view_mean,
)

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


def _window_batch(rng: np.random.Generator) -> dict:
    """Two images' landmarks in a 64-px window, some of them without weight."""
    return {
        "uv": jnp.asarray(rng.uniform(5, 58, (2, len(TANGO_LANDMARKS), 2))),
        "weight": jnp.asarray(rng.integers(0, 2, (2, len(TANGO_LANDMARKS))), jnp.float64),
        "valid": jnp.ones(2),
    }


def test_coordinate_weight_adds_the_l1_of_the_decoded_points(tiny):
    cfg, ds, truth = tiny
    rng = np.random.default_rng(0)
    out = jnp.asarray(rng.uniform(0, 1, (2, 16, 16, len(TANGO_LANDMARKS))))
    batch = _window_batch(rng)
    plain = landmark_task(ds, TANGO_LANDMARKS, cfg, truth).loss(out, batch)
    mixed = landmark_task(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, coord_weight=0.5), truth).loss(out, batch)
    centres = input_to_heatmap(batch["uv"], 4.0)
    target = gaussian_heatmaps(centres, 16, 16, cfg.heatmaps.sigma)
    assert float(plain) == pytest.approx(float(heatmap_mse(out, target, batch["weight"])), rel=1e-12)
    extra = coordinate_l1(soft_argmax(out, radius=cfg.heatmaps.radius), centres, batch["weight"])
    assert float(mixed - plain) == pytest.approx(0.5 * float(extra), rel=1e-9)
    assert float(extra) > 0


@pytest.mark.parametrize("loss", ["mse", "softmax_kl"])
def test_landmark_weights_weigh_each_landmarks_term_of_the_loss(tiny, loss):
    cfg, ds, truth = tiny
    rng = np.random.default_rng(3)
    out = jnp.asarray(rng.uniform(0, 1, (2, 16, 16, len(TANGO_LANDMARKS))))
    batch = _window_batch(rng)
    w = np.linspace(0.5, 3.0, len(TANGO_LANDMARKS))
    weighted = landmark_task(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, loss=loss, landmark_weights=tuple(w)), truth)
    target = gaussian_heatmaps(input_to_heatmap(batch["uv"], 4.0), 16, 16, cfg.heatmaps.sigma)
    expected = heatmap_loss(loss, out, target, batch["weight"] * jnp.asarray(w))
    assert float(weighted.loss(out, batch)) == pytest.approx(float(expected), rel=1e-12)
    plain = landmark_task(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, loss=loss), truth).loss(out, batch)
    assert float(weighted.loss(out, batch)) != pytest.approx(float(plain), rel=1e-6)


def test_landmark_weights_are_one_per_landmark_and_positive(tiny):
    cfg, ds, truth = tiny
    with pytest.raises(JaxposeInputError, match="3 weights for 11 landmarks"):
        landmark_task(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, landmark_weights=(1.0, 2.0, 3.0)), truth)
    for bad in ("[1, 0, 1]", "[1, -2]", "[.nan]"):
        with pytest.raises(JaxposeInputError, match="landmark_weights"):
            load_config(None, [f"heatmaps.landmark_weights={bad}"])
    assert load_config(None, ["heatmaps.landmark_weights=[1, 2]"]).heatmaps.landmark_weights == (1.0, 2.0)


def test_softmax_kl_loss_and_its_coordinate_term_read_the_softmax_maps(tiny):
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, loss="softmax_kl", coord_weight=0.5)
    rng = np.random.default_rng(1)
    out = jnp.asarray(rng.normal(0, 2, (2, 16, 16, len(TANGO_LANDMARKS))))
    batch = _window_batch(rng)
    centres = input_to_heatmap(batch["uv"], 4.0)
    target = gaussian_heatmaps(centres, 16, 16, cfg.heatmaps.sigma)
    uv = soft_argmax(softmax_maps(out, cfg.heatmaps.sigma), radius=cfg.heatmaps.radius)
    expected = softmax_kl(out, target, batch["weight"]) + 0.5 * coordinate_l1(uv, centres, batch["weight"])
    got = landmark_task(ds, TANGO_LANDMARKS, cfg, truth).loss(out, batch)
    assert float(got) == pytest.approx(float(expected), rel=1e-9)


def test_softmax_kl_net_predicts_from_its_softmax_maps_alone_and_in_an_ensemble(tiny):
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, loss="softmax_kl")
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(4)
    uv, conf, _ = predict_all(task, cfg, variables, idx, 4, 1)
    samples = [task.sample(int(i), None) for i in idx]
    images = np.stack([b["image"] for b in samples])
    affines = np.stack([b["affine"] for b in samples])
    # The reference jitted: op by op, the nets' forward passes were ~160 compilations.
    reference_maps = jax.jit(lambda v: softmax_maps(task.model.apply(v, to_input(jnp.asarray(images)), train=False),
                                                    cfg.heatmaps.sigma))
    maps = reference_maps(variables)
    expected_uv, expected_conf = decode_to_image(config_decoder(cfg.heatmaps), maps, jnp.asarray(affines), 64)
    np.testing.assert_allclose(uv, expected_uv, rtol=1e-6)  # float32 maps
    np.testing.assert_allclose(conf, expected_conf, rtol=1e-6)
    # The ensemble averages maps, not logits: a second model's maps change the mean map.
    other = init_variables(task.model, (1, 64, 64, 1), seed=1, scheme="he")
    _, conf2, _ = predict_all(task, cfg, stack_variables([variables, other]), idx, 4, 1, ensemble=True)
    maps2 = reference_maps(other)
    np.testing.assert_allclose(conf2, np.asarray(((maps + maps2) / 2).max(axis=(1, 2))), rtol=1e-6)


def _position_dependent_maps(images):
    """Maps that no turn leaves alone: each pixel's value times a ramp, k = 2 ramps."""
    h, w = images.shape[1:]
    ramps = jnp.stack([jnp.arange(h)[:, None] * jnp.ones(w), jnp.ones(h)[:, None] * jnp.arange(w) ** 2], -1)
    return images[..., None].astype(jnp.float64) * (1.0 + ramps)


_TURNS = {1: [0], 2: [0, 2], 4: [0, 1, 2, 3]}
_MIRRORS = {1: [()], 2: [(), (2,)], 4: [(), (2,), (1,), (1, 2)]}


@pytest.mark.parametrize("kind", ["turns", "mirrors"])
@pytest.mark.parametrize("n", [1, 2, 4])
def test_view_mean_averages_the_maps_brought_back_and_is_equivariant_under_its_views(kind, n):
    shape = (3, 6, 6) if kind == "turns" else (3, 4, 6)
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, shape), jnp.uint8)
    views = quarter_turns(n) if kind == "turns" else mirrors(n)
    got = view_mean(_position_dependent_maps, images, views)
    if kind == "turns":
        ops = [(lambda x, k=k: np.rot90(x, k, (1, 2)), lambda m, k=k: np.rot90(m, -k, (1, 2))) for k in _TURNS[n]]
    else:
        ops = [(lambda x, a=a: np.flip(x, a),) * 2 for a in _MIRRORS[n]]
    expected = np.mean([back(_position_dependent_maps(to(np.asarray(images)))) for to, back in ops], 0)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # The mean over a group of views commutes with each of them; the maps alone (n = 1) do not
    # commute with a half turn.
    to = ops[-1][0] if n > 1 else (lambda x: np.rot90(x, 2, (1, 2)))
    moved = view_mean(_position_dependent_maps, jnp.asarray(to(np.asarray(images))), views)
    assert np.allclose(moved, to(np.asarray(got)), rtol=1e-12) == (n > 1)


def test_test_rotations_average_the_nets_maps_over_quarter_turns(tiny):
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, loss="softmax_kl", test_rotations=4)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(4)
    _, conf, _ = predict_all(task, cfg, variables, idx, 4, 1)
    images = jnp.asarray(np.stack([task.sample(int(i), None)["image"] for i in idx]))
    net = lambda x: softmax_maps(task.model.apply(variables, to_input(x), train=False), cfg.heatmaps.sigma)  # noqa: E731
    maps = np.mean([np.rot90(net(jnp.rot90(images, k, axes=(1, 2))), -k, (1, 2)) for k in range(4)], 0)
    np.testing.assert_allclose(conf, maps.max(axis=(1, 2)), rtol=1e-5)  # float32 maps
    _, plain, _ = predict_all(task, _with_heatmaps(cfg, test_rotations=1), variables, idx, 4, 1)
    assert not np.allclose(plain, conf, rtol=1e-3)


def test_test_views_must_form_a_group():
    with pytest.raises(JaxposeInputError, match="test_rotations must be 1, 2 or 4"):
        HeatmapConfig(test_rotations=3)
    with pytest.raises(JaxposeInputError, match="test_flips must be 1, 2 or 4"):
        DetectorConfig(test_flips=3)


@pytest.mark.parametrize("first_margin,recrop_margin", [(None, None), (1.6, None), (1.6, 1.0)])
def test_recrop_predicts_again_around_the_box_of_the_previous_landmarks(tiny, first_margin, recrop_margin):
    cfg, ds, truth = tiny
    recrop = 1  # covers the first pass too
    cfg = _with_heatmaps(cfg, recrop=recrop, first_margin=first_margin, recrop_margin=recrop_margin)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    # Shifted boxes, as from a detector: the untrained net's points differ from them.
    boxes = truth.boxes + np.array([6.0, -4.0, 6.0, -4.0])
    uv, conf, valid = predict_landmarks(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes)
    expected_boxes = boxes
    for p in range(1 + recrop):
        margin = (first_margin or cfg.heatmaps.margin) if p == 0 else (recrop_margin or cfg.heatmaps.margin)
        passed = landmark_task(ds, TANGO_LANDMARKS, cfg, truth, boxes=expected_boxes, margin=margin)
        expected = predict_all(passed, cfg, variables, idx, 4, 1)
        expected_boxes = np.asarray(landmark_boxes(jnp.asarray(expected[0]), ds.camera, cfg.landmarks.margin))
        if p == 0:
            first_boxes = expected_boxes
    np.testing.assert_allclose(uv, expected[0], atol=1e-6)
    np.testing.assert_allclose(conf, expected[1], atol=1e-6)
    assert valid.all() and np.all(np.isfinite(uv))
    if first_margin is not None:
        # The first crops are looser than the later ones, so the second pass starts elsewhere.
        plain = landmark_task(ds, TANGO_LANDMARKS, cfg, truth, boxes=boxes)
        plain_uv = predict_all(plain, cfg, variables, idx, 4, 1)[0]
        plain_boxes = landmark_boxes(jnp.asarray(plain_uv), ds.camera, cfg.landmarks.margin)
        assert not np.allclose(first_boxes, np.asarray(plain_boxes), atol=1e-3)


def test_chains_of_passes_give_their_candidates_side_by_side(tiny, capsys):
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, candidates=2, first_margin=(1.6, 1.15))
    assert cfg.heatmaps.points_per_landmark == 4
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    boxes = truth.boxes + np.array([6.0, -4.0, 6.0, -4.0])
    uv, conf, valid = predict_landmarks(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes, candidates=True,
                                        progress=True)
    assert uv.shape == (len(ds), len(TANGO_LANDMARKS), 4, 2) and conf.shape == uv.shape[:3]
    bars = capsys.readouterr().err  # one progress bar per pass, named
    passes = 1 + cfg.heatmaps.recrop
    assert all(f"landmarks, chain {c}/2, pass {p}/{passes}" in bars for c in (1, 2) for p in range(1, passes + 1)), bars
    # Each chain as a run of its own margin alone (no progress bars: the same points).
    for chain, margin in enumerate((1.6, 1.15)):
        alone = predict_landmarks(ds, TANGO_LANDMARKS, _with_heatmaps(cfg, first_margin=margin), truth, variables, idx,
                                  boxes, candidates=True)
        np.testing.assert_array_equal(uv[:, :, 2 * chain:2 * chain + 2], alone[0])
        np.testing.assert_array_equal(conf[:, :, 2 * chain:2 * chain + 2], alone[1])
    assert not np.allclose(uv[:, :, 0], uv[:, :, 2], atol=1e-3)
    with pytest.raises(JaxposeInputError, match=r"first_margin \[1.6, 1.15\].*as candidates"):
        predict_landmarks(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes)


def test_a_quarter_turned_chain_with_four_test_views_predicts_the_upright_chains_points(tiny):
    # The four test views of a crop turned by 90 degrees are the upright crop's four views, so
    # the averaged maps, and the points mapped back to the image, are the same.
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, test_rotations=4, loss="softmax_kl")
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    boxes = truth.boxes + np.array([6.0, -4.0, 6.0, -4.0])
    upright = predict_landmarks(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes, candidates=True)
    turned = _with_heatmaps(cfg, first_margin=(1.25, 1.25), chain_rotation_deg=(90.0, 45.0))
    uv, conf, valid = predict_landmarks(ds, TANGO_LANDMARKS, turned, truth, variables, idx, boxes, candidates=True)
    assert uv.shape[2] == 2 and np.all(np.isfinite(uv))
    np.testing.assert_allclose(conf[:, :, :1], upright[1], atol=1e-4)
    # The untrained net's maps are flat: where two peaks nearly tie, the float rounding of the
    # turned convolutions can pick the other one, so most points, not all, agree exactly.
    err = np.linalg.norm(uv[:, :, :1] - upright[0], axis=-1)
    assert np.mean(err < 1e-3) > 0.8
    # An eighth of a turn is another view: other points.
    assert np.mean(np.linalg.norm(uv[:, :, 1:] - upright[0], axis=-1) < 1e-3) < 0.2
    crop = lambda turn: landmark_task(ds, TANGO_LANDMARKS, cfg, truth, boxes=boxes, rotation_deg=turn).sample(0, None)  # noqa: E731
    np.testing.assert_array_equal(crop(90.0)["image"], np.rot90(crop(0.0)["image"], -1))


def test_view_voters_are_the_first_chain_one_view_at_a_time(tiny):
    # Voter v is the first chain's margin and turn, one view, every crop turned by v half turns
    # more (two test views): the chain predict_landmarks runs with those settings, re-cropped
    # on its own landmarks.
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, test_rotations=2, view_voters=True, candidates=2, recrop=1, first_margin=(1.4, 1.2),
                         chain_rotation_deg=(45.0, 0.0))
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    boxes = truth.boxes + np.array([6.0, -4.0, 6.0, -4.0])
    uv, conf, valid = predict_voters(ds, TANGO_LANDMARKS, cfg, truth, variables, idx, boxes)
    assert uv.shape == (len(ds), 2, len(TANGO_LANDMARKS), 2, 2) and conf.shape == uv.shape[:-1] and valid.all()
    for v, turn in enumerate((45.0, 225.0)):
        alone = _with_heatmaps(cfg, test_rotations=1, view_voters=False, first_margin=1.4, chain_rotation_deg=(turn,))
        want = predict_landmarks(ds, TANGO_LANDMARKS, alone, truth, variables, idx, boxes, candidates=True)
        np.testing.assert_array_equal(uv[:, v], want[0])
        np.testing.assert_array_equal(conf[:, v], want[1])
    # The untrained net is not equivariant under a half turn: the voters see other crops.
    assert np.mean(np.linalg.norm(uv[:, 0] - uv[:, 1], axis=-1) < 1e-3) < 0.5


def test_view_voters_need_test_views_and_turn_with_the_first_chain():
    assert HeatmapConfig(test_rotations=4, view_voters=True).voter_rotations == (0.0, 90.0, 180.0, 270.0)
    assert HeatmapConfig(test_rotations=2, view_voters=True, first_margin=(1.6, 4.0),
                         chain_rotation_deg=(45.0, 0.0)).voter_rotations == (45.0, 225.0)
    assert HeatmapConfig(test_rotations=4).voter_rotations == ()
    with pytest.raises(JaxposeInputError, match="heatmaps.view_voters needs heatmaps.test_rotations 2 or 4"):
        HeatmapConfig(view_voters=True)


def test_chain_rotations_are_one_per_chain():
    assert HeatmapConfig(first_margin=(1.6, 1.2)).chain_rotations == (0.0, 0.0)
    assert HeatmapConfig(first_margin=[1.6, 1.2], chain_rotation_deg=[0, 45]).chain_rotations == (0, 45)
    with pytest.raises(JaxposeInputError, match=r"one turn per chain of heatmaps.first_margin \[1.6, 1.2\]"):
        HeatmapConfig(first_margin=(1.6, 1.2), chain_rotation_deg=(45.0,))
    with pytest.raises(JaxposeInputError, match="must be finite"):
        HeatmapConfig(chain_rotation_deg=(float("nan"),))


@pytest.mark.parametrize("key,value", [("margin", 0.0), ("first_margin", -1.0), ("first_margin", float("nan")),
                                       ("first_margin", (1.6, 0.0)), ("recrop_margin", -1.0)])
def test_crop_margins_must_be_positive(key, value):
    with pytest.raises(JaxposeInputError, match=f"heatmaps.{key} must be a positive number"):
        HeatmapConfig(**{key: value})


@pytest.mark.parametrize("value", [100, 16, 0, 128.0, "128", True])
def test_landmark_crop_must_be_a_multiple_of_32(value):
    with pytest.raises(JaxposeInputError, match="heatmaps.input_size must be a positive multiple of 32"):
        HeatmapConfig(input_size=value)
    assert HeatmapConfig(input_size=96).input_size == 96


def test_first_margin_reads_a_number_or_a_list():
    assert load_config(None, ["heatmaps.first_margin=1.6"]).heatmaps.chain_margins == (1.6,)
    assert load_config(None, ["heatmaps.first_margin=[1.6, 1.15]"]).heatmaps.chain_margins == (1.6, 1.15)
    assert load_config(None, ["heatmaps.margin=1.2"]).heatmaps.chain_margins == (1.2,)
    assert HeatmapConfig(first_margin=[1.6, 1.15]).first_margin == (1.6, 1.15)
    with pytest.raises(JaxposeInputError, match="empty list runs no pass"):
        load_config(None, ["heatmaps.first_margin=[]"])


def test_rectangular_detector_window_letterboxes_the_image_at_its_aspect(tiny):
    cfg, ds, truth = tiny
    cfg = dataclasses.replace(
        cfg, detector=DetectorConfig(model=TINY, input_size=96, input_height=64, loss="softmax_kl")
    )
    task = detector_task(ds, cfg, truth)
    assert task.window == (96, 64)
    sample = task.sample(0, None)
    assert sample["image"].shape == (64, 96)
    # The 192 x 120 image fills the window's width: no stretch, the labels follow the warp.
    A = sample["affine"]
    np.testing.assert_allclose(A[0, 0], A[1, 1])
    np.testing.assert_allclose(A[0, 0], 96 / ds.camera.width)
    variables = init_variables(task.model, (1, 64, 96, 1), seed=0, scheme="he")
    boxes, conf, valid = predict_all(task, cfg, variables, np.arange(4), 4, 1)
    assert boxes.shape == (4, 4) and valid.all() and np.all(np.isfinite(boxes)) and np.all(np.isfinite(conf))
    # With test_flips the centre map is the mean over the window's mirror images.
    flipped = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, test_flips=4))
    _, conf4, _ = predict_all(task, flipped, variables, np.arange(4), 4, 1)
    images = np.stack([task.sample(i, None)["image"] for i in range(4)])
    centre = jax.jit(lambda x: detector_maps(task.model.apply(variables, to_input(x), train=False), "softmax_kl",
                                             cfg.detector.sigma)[..., 0])  # jitted: one compilation, not one per op
    mean = np.mean([np.flip(centre(jnp.asarray(np.flip(images, a))), a) for a in [(), (2,), (1,), (1, 2)]], 0)
    # An untrained net's maps are nearly flat: the views differ by ~1e-4, far above float32's.
    np.testing.assert_allclose(conf4, mean.max(axis=(1, 2)), rtol=2e-6)
    assert np.max(np.abs(conf4 / conf - 1)) > 1e-4


def test_the_detector_predicts_at_its_test_windows_too(tiny, capsys):
    """detector.test_windows: box_candidates boxes from each further window after the training
    window's; the image letterboxed into the larger window, its maps decoded with sizes in the
    training window's units, back to image pixels. The top box stays the training window's."""
    cfg, ds, truth = tiny
    det = DetectorConfig(model=TINY, input_size=96, input_height=64, loss="softmax_kl", box_candidates=2)
    cfg = dataclasses.replace(cfg, detector=det)
    task = detector_task(ds, cfg, truth)
    variables = init_variables(task.model, (1, 64, 96, 1), seed=0, scheme="he")
    idx = np.arange(4)
    both = dataclasses.replace(cfg, detector=dataclasses.replace(det, test_windows=((192, 128),)))
    assert both.detector.n_boxes == 4
    boxes, conf, valid = detector_boxes(ds, both, truth, variables, idx, candidates=True, progress=True)
    assert boxes.shape == (4, 4, 4) and conf.shape == (4, 4) and valid.all()
    bars = capsys.readouterr().err
    assert "detector boxes at 96x64" in bars and "detector boxes at 192x128" in bars, bars
    batch = det.train.batch_size  # detector_boxes' batches (the 4 images padded to it): the same program
    own, own_conf, _ = predict_all(task, cfg, variables, idx, batch, 1, candidates=True)
    np.testing.assert_array_equal(boxes[:, :2], own)
    np.testing.assert_array_equal(conf[:, :2], own_conf)
    np.testing.assert_array_equal(detector_boxes(ds, both, truth, variables, idx)[0],
                                  predict_all(task, cfg, variables, idx, batch, 1)[0])
    wide = detector_task(ds, both, truth, (192, 128))
    samples = [wide.sample(i, None) for i in idx]
    assert wide.window == (192, 128) and samples[0]["image"].shape == (128, 192)
    A = np.stack([s["affine"] for s in samples])  # image -> window: x_w = a x + b, one a for both axes
    np.testing.assert_allclose(A[:, :, :2], 2 * np.stack([task.sample(i, None)["affine"] for i in idx])[:, :, :2])
    images = jnp.stack([s["image"] for s in samples])
    window_boxes, window_conf = jax.jit(lambda v: decode_boxes(  # jitted: op by op, ~100 compilations
        detector_maps(wide.model.apply(v, to_input(images), train=False), "softmax_kl", det.sigma),
        192, det.radius, size_unit=96))(variables)
    expected = (np.asarray(window_boxes) - np.tile(A[:, :, 2], 2)) / A[:, :1, 0]
    np.testing.assert_allclose(boxes[:, 2], expected, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(conf[:, 2], window_conf, rtol=1e-6)


def test_the_detectors_box_candidates_are_its_top_box_then_lesser_peaks(tiny):
    cfg, ds, truth = tiny
    cfg = dataclasses.replace(cfg, detector=DetectorConfig(model=TINY, input_size=96, input_height=64,
                                                           loss="softmax_kl", box_candidates=3))
    task = detector_task(ds, cfg, truth)
    variables = init_variables(task.model, (1, 64, 96, 1), seed=0, scheme="he")
    top, top_conf, _ = predict_all(task, cfg, variables, np.arange(4), 4, 1)
    boxes, conf, valid = predict_all(task, cfg, variables, np.arange(4), 4, 1, candidates=True)
    assert boxes.shape == (4, 3, 4) and conf.shape == (4, 3) and valid.all()
    np.testing.assert_allclose(boxes[:, 0], top, atol=1e-5)
    np.testing.assert_allclose(conf[:, 0], top_conf, atol=1e-6)
    assert np.all(np.diff(conf, axis=1) <= 1e-7)  # each peak's map holds less than the one before


@pytest.mark.parametrize("passes", [1, 2])
def test_the_landmark_net_checks_the_detectors_box_candidates(tiny, capsys, passes):
    """Candidate k's score is the net's mean confidence after ``passes`` one-view upright
    passes from it (the first chain's first margin, then re-crops: the first chain of
    predict_landmarks, one view); the choice switches from candidate 0 where another scores
    box_switch_ratio times higher."""
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, test_rotations=4, first_margin=(1.4, 1.15), chain_rotation_deg=(45, 0), candidates=2,
                         recrop=2, recrop_margin=1.0)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(2, len(ds))
    shifted = truth.boxes + np.array([40.0, 20.0, 40.0, 20.0])
    cands = np.stack([truth.boxes[idx], shifted[idx], truth.boxes[idx]], 1)

    def switch(ratio):
        return dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, box_switch_ratio=ratio,
                                                                     box_check_passes=passes))

    boxes, choice, scores = choose_boxes(ds, TANGO_LANDMARKS, switch(1.0), truth, variables, idx, cands, progress=True)
    bars = capsys.readouterr().err
    assert all(f"box check {k}/3, pass {passes}/{passes}" in bars for k in (1, 2, 3)), bars
    check = _with_heatmaps(cfg, test_rotations=1, first_margin=1.4, chain_rotation_deg=(), candidates=1,
                           recrop=passes - 1)
    cropped = []  # per candidate, the boxes its last pass cropped around
    for k, rows in enumerate((truth.boxes, shifted)):
        _, conf, _ = predict_landmarks(ds, TANGO_LANDMARKS, check, truth, variables, idx, rows)
        np.testing.assert_allclose(scores[:, k], conf.mean(-1))
        if passes == 1:
            cropped.append(rows[idx])
        else:  # the re-crop scores other crops than the first pass, around its landmarks' box
            uv, first_conf, valid = predict_landmarks(ds, TANGO_LANDMARKS, _with_heatmaps(check, recrop=0), truth,
                                                      variables, idx, rows)
            assert not np.allclose(scores[:, k], first_conf.mean(-1))
            found = np.asarray(landmark_boxes(jnp.asarray(uv), ds.camera, cfg.landmarks.margin))
            cropped.append(np.where(valid[:, None], found, rows[idx]))
    np.testing.assert_array_equal(scores[:, 0], scores[:, 2])  # the same box, the same score: no switch to it
    expected = np.where(scores[:, 1] > scores[:, 0], 1, 0)
    assert 0 < expected.sum() < len(idx)  # the untrained net prefers either box somewhere
    np.testing.assert_array_equal(choice, expected)
    np.testing.assert_allclose(boxes, np.stack(cropped, 1)[np.arange(len(idx)), expected])
    never = choose_boxes(ds, TANGO_LANDMARKS, switch(1e9), truth, variables, idx, cands)
    np.testing.assert_array_equal(never[1], 0)
    np.testing.assert_allclose(never[0], cropped[0])


def test_the_box_check_weighs_each_score_by_the_detectors_confidence(tiny):
    """With detector.box_confidence_power p, candidate k is rated score_k * conf_k**p (conf
    clipped at 0) and the switch rule compares the ratings; the scores returned stay the
    net's own."""
    cfg, ds, truth = tiny
    cfg = _with_heatmaps(cfg, test_rotations=1, first_margin=1.4, candidates=1, recrop=0)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    variables = init_variables(task.model, (1, 64, 64, 1), seed=0, scheme="he")
    idx = np.arange(len(ds))
    shifted = truth.boxes + np.array([40.0, 20.0, 40.0, 20.0])
    cands = np.stack([truth.boxes[idx], shifted[idx]], 1)

    def rule(power):
        return dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, box_switch_ratio=1.0,
                                                                     box_confidence_power=power))

    _, plain, scores = choose_boxes(ds, TANGO_LANDMARKS, rule(0.0), truth, variables, idx, cands)
    assert 0 < plain.sum() < len(idx)  # the untrained net prefers either box somewhere
    # The detector's confidence: candidate 1 a tenth of candidate 0's, or negative (an MSE map).
    conf = np.stack([np.full(len(idx), 0.8), np.where(idx % 2, 0.08, -0.1)], 1)
    _, choice, weighted_scores = choose_boxes(ds, TANGO_LANDMARKS, rule(0.5), truth, variables, idx, cands,
                                              candidate_confidence=conf)
    np.testing.assert_array_equal(weighted_scores, scores)
    rated = scores * np.clip(conf, 0, None) ** 0.5
    np.testing.assert_array_equal(choice, (rated[:, 1] > rated[:, 0]).astype(int))
    assert not choice[idx % 2 == 0].any()  # a confidence <= 0 never wins
    assert (choice < plain).any()  # a switch the net's score alone made is undone
    with pytest.raises(JaxposeInputError, match="box_confidence_power 0.5: .*confidence"):
        choose_boxes(ds, TANGO_LANDMARKS, rule(0.5), truth, variables, idx, cands)
    with pytest.raises(JaxposeInputError, match="box_confidence_power"):
        dataclasses.replace(cfg.detector, box_confidence_power=-1.0)


def test_the_tasks_carry_their_sampling_weights_over_the_dataset(tiny):
    cfg, ds, truth = tiny
    assert landmark_task(ds, TANGO_LANDMARKS, cfg, truth).weights is None  # uniform: each image once an epoch
    sampling = SamplingConfig(side_view_weight=2.0, small_box_weight=3.0, small_box_px=1e6)  # every box small
    train = dataclasses.replace(cfg.train, sampling=sampling)
    det = dataclasses.replace(cfg.detector, train=train)
    lm = landmark_task(ds, TANGO_LANDMARKS, dataclasses.replace(cfg, train=train), truth).weights
    dt = detector_task(ds, dataclasses.replace(cfg, detector=det), truth).weights
    expected = sampling_weights(ds.q, ds.t, truth.boxes, sampling)
    assert lm.shape == (len(ds),) and set(np.unique(lm)) <= {3.0, 6.0}
    np.testing.assert_array_equal(lm, expected)
    np.testing.assert_array_equal(dt, expected)
