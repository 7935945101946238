"""Training: resume after a kill, NaN stop, config mismatch, metrics, overfitting, ensemble,
the weights' moving average."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxpose.config import Config, DataConfig, config_to_dict
from jaxpose.data import fold_indices, open_split
from jaxpose.data.synthetic import write_dataset
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.models import init_variables
from jaxpose.train.checkpoint import Checkpoints, config_differences
from jaxpose.train.config import HeatmapConfig, ModelConfig, TrainConfig
from jaxpose.train.ensemble import ensemble_heatmaps, stack_variables
from jaxpose.train.loader import Loader
from jaxpose.data.crops import colour_jitter
from jaxpose.train.loop import PRECISE_BN_FILE, TrainingDiverged, _MetricsLog, precise_batch_stats, train
from jaxpose.train.sharding import batch_mesh
from jaxpose.train.state import TrainState, ema_update, lr_schedule
from jaxpose.train.tasks import ground_truth, landmark_task, predict_all, to_input

TINY = ModelConfig(width=8, stage1_planes=8, stage1_blocks=1, stage_modules=(1, 1), stage_blocks=(1, 1), head="quarter")


def tiny_config(root: str, **train) -> Config:
    return Config(
        data=DataConfig(root=root),
        model=TINY,
        heatmaps=HeatmapConfig(input_size=64, sigma=1.5, decoder="soft_argmax_window", radius=4),
        train=TrainConfig(
            epochs=1, batch_size=4, lr_step_epochs=(), checkpoint_every=2, workers=2, prefetch=2, log_every=2, **train
        ),
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, n=30, seed=0, scale=0.1, progress=False)
    cfg = tiny_config(str(root))
    ds = open_split(root, "train")
    truth = ground_truth(ds, TANGO_LANDMARKS, cfg.landmarks.margin)
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, truth)
    train_idx, held = fold_indices(len(ds), 1, 6)
    return cfg, ds, task, train_idx, held


@pytest.fixture(scope="module")
def uninterrupted(tiny, tmp_path_factory):
    cfg, _, task, train_idx, _ = tiny
    out = tmp_path_factory.mktemp("run_a")
    state = train(task, cfg.train, train_idx, out, config=config_to_dict(cfg), progress=False)
    return out, state


def _same(a, b) -> bool:
    # Exact equality on the host: jnp.array_equal would compile two small programs per leaf shape.
    return jax.tree.all(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b))


class Kill(Exception):
    pass


def test_resume_after_kill_equals_uninterrupted(tiny, uninterrupted, tmp_path):
    cfg, _, task, train_idx, _ = tiny
    _, reference = uninterrupted

    def kill_at_3(step):
        if step == 3:
            raise Kill

    every_step = dataclasses.replace(cfg.train, log_every=1)  # a record past the checkpoint
    with pytest.raises(Kill):
        train(task, every_step, train_idx, tmp_path, config=config_to_dict(cfg), progress=False, on_step=kill_at_3)
    assert Checkpoints(tmp_path / "checkpoints", 2, 2).latest_step() == 2
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"task": "landm')  # killed in the middle of an append
    resumed = train(task, every_step, train_idx, tmp_path, config=config_to_dict(cfg), resume=True, progress=False)
    assert int(resumed.step) == int(reference.step) == 5
    assert _same(resumed.params, reference.params) and _same(resumed.batch_stats, reference.batch_stats)
    assert _same(resumed.opt_state, reference.opt_state)
    assert not _same(resumed.params, init_variables(task.model, (1, 64, 64, 1), 0)["params"])
    # One record per step (step 3's written once, by the resumed run), with the uninterrupted
    # run's losses: its records (every 2 steps) average the same steps' losses.
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]
    losses = [r["loss"] for r in records]
    ref = [json.loads(line) for line in (uninterrupted[0] / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in ref] == [(2, np.mean(losses[:2])), (4, np.mean(losses[2:4])), (5, losses[4])]


def test_a_metrics_log_with_a_broken_record_before_its_end_is_an_error(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_text('{"step": 1, "loss": 1.0}\nnot a record\n{"step": 2, "loss": 0.5}\n')
    with pytest.raises(JaxposeInputError, match=r"metrics.jsonl: line 2 is not a metrics record"):
        _MetricsLog(log, "landmarks", 2)
    assert log.read_text().count("\n") == 3  # left as it was


@pytest.mark.parametrize("decay", [0.5, 0.999])
def test_the_moving_average_follows_its_recurrence(decay):
    """d_t = min(decay, (1 + t) / (10 + t)) after update t; average <- d_t average + (1 - d_t) latest,
    for the parameters and the BN statistics, in their own dtype."""
    variables = {"params": {"w": jnp.array([1.0, -2.0], jnp.float32)}, "batch_stats": {"mean": jnp.zeros(2, jnp.float32)}}
    state = TrainState.create(None, variables, optax.sgd(0.1), ema_decay=decay)
    @jax.jit
    def step(s, g, bs):  # as the training loop does it
        s = s.apply_gradients(g, bs)
        return s.replace(ema=ema_update(s.ema, {"params": s.params, "batch_stats": s.batch_stats}, decay, s.step))

    w, mean = np.array([1.0, -2.0]), np.zeros(2)
    avg_w, avg_mean = w.copy(), mean.copy()
    for t in range(1, 6):
        grad, stats = np.array([0.5, t]), np.array([t, -t], float)
        state = step(state, {"w": jnp.asarray(grad, jnp.float32)}, {"mean": jnp.asarray(stats, jnp.float32)})
        w, mean = w - 0.1 * grad, stats
        d = min(decay, (1 + t) / (10 + t))
        avg_w, avg_mean = d * avg_w + (1 - d) * w, d * avg_mean + (1 - d) * mean
    np.testing.assert_allclose(state.ema["params"]["w"], avg_w, rtol=1e-6)
    np.testing.assert_allclose(state.ema["batch_stats"]["mean"], avg_mean, rtol=1e-6)
    np.testing.assert_allclose(state.params["w"], w, rtol=1e-6)  # the training weights are the optimiser's
    assert state.ema["params"]["w"].dtype == jnp.float32
    assert state.variables is state.ema and set(state.checkpoint_tree()) == {"step", "params", "batch_stats", "opt_state", "ema"}
    off = TrainState.create(None, variables, optax.sgd(0.1))
    assert off.ema is None and "ema" not in off.checkpoint_tree() and off.variables["params"] is off.params


def test_the_moving_average_changes_no_training_step_resumes_and_takes_precise_bn(tiny, uninterrupted, tmp_path):
    cfg, _, task, train_idx, _ = tiny
    _, reference = uninterrupted
    run = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, ema_decay=0.5, bn_stats_images=8))

    def kill_at_3(step):
        if step == 3:
            raise Kill

    once = dataclasses.replace(run.train, checkpoint_every=1000)  # the last step's checkpoint alone
    whole = train(task, once, train_idx, tmp_path / "a", config=config_to_dict(run), progress=False)
    assert _same(whole.params, reference.params) and _same(whole.batch_stats, reference.batch_stats)
    assert whole.variables is whole.ema and not _same(whole.ema["params"], whole.params)
    # Precise BN gives the statistics of the averaged weights, to the average.
    batches = Loader(task.sample, train_idx, 4, cfg.train.seed).iterate(5, 7)
    averaged = whole.replace(params=whole.ema["params"])
    expected = precise_batch_stats(averaged, batches, cfg.train.augment, batch_mesh(), jax.random.key(cfg.train.seed))
    assert jax.tree.all(jax.tree.map(lambda a, b: np.allclose(a, b, rtol=1e-5, atol=1e-7), whole.ema["batch_stats"], expected))
    with pytest.raises(Kill):
        train(task, run.train, train_idx, tmp_path / "b", config=config_to_dict(run), progress=False, on_step=kill_at_3)
    resumed = train(task, run.train, train_idx, tmp_path / "b", config=config_to_dict(run), resume=True, progress=False)
    assert _same(resumed.ema, whole.ema) and _same(resumed.params, whole.params)
    # A run without the average cannot continue one with it: the decay is checked with the config.
    with pytest.raises(JaxposeInputError, match=r"train\.ema_decay: checkpoint has 0\.5, this run has 0\.0"):
        train(task, cfg.train, train_idx, tmp_path / "b", config=config_to_dict(cfg), resume=True, progress=False)


def test_existing_run_needs_resume_and_the_same_config(tiny, uninterrupted):
    cfg, _, task, train_idx, _ = tiny
    out, _ = uninterrupted
    with pytest.raises(JaxposeInputError, match="--resume"):
        train(task, cfg.train, train_idx, out, config=config_to_dict(cfg), progress=False)
    other = dataclasses.replace(cfg, heatmaps=dataclasses.replace(cfg.heatmaps, sigma=2.0))
    with pytest.raises(JaxposeInputError, match=r"heatmaps\.sigma: checkpoint has 1\.5, this run has 2\.0"):
        train(task, cfg.train, train_idx, out, config=config_to_dict(other), resume=True, progress=False)


def test_metrics_are_jsonl_with_both_throughputs(uninterrupted):
    out, _ = uninterrupted
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2, 4, 5]
    for r in records:
        assert np.isfinite(r["loss"]) and r["loss"] > 0
        assert r["step_images_per_s"] > 0 and r["loader_images_per_s"] > 0 and r["lr"] == 1e-3


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny, tmp_path):
    cfg, _, task, train_idx, _ = tiny
    loader = Loader(task.sample, train_idx, 4, cfg.train.seed)
    seen = set(loader.batch_indices(0)) | set(loader.batch_indices(1)) | set(loader.batch_indices(2))
    poisoned = next(i for i in loader.batch_indices(3) if i not in seen)  # first used at step 4

    def sample(i, rng):
        s = task.sample(i, rng)
        return {**s, "uv": s["uv"] * np.nan} if i == poisoned else s

    bad = dataclasses.replace(task, sample=sample)
    with pytest.raises(TrainingDiverged, match=r"nan at step 4.*last good checkpoint is step 2"):
        train(bad, cfg.train, train_idx, tmp_path, config=config_to_dict(cfg), progress=False)
    assert Checkpoints(tmp_path / "checkpoints", 2, 2).latest_step() == 2


def test_corrupt_image_is_skipped_and_logged(tiny, tmp_path, caplog):
    cfg, ds, task, train_idx, _ = tiny
    loader = Loader(task.sample, train_idx, 4, cfg.train.seed)
    victim = loader.batch_indices(0)[1]
    path = ds.image_path(victim)
    original = path.read_bytes()
    try:
        path.write_bytes(b"not a jpeg")
        batch = loader.build(0)
    finally:
        path.write_bytes(original)
    assert batch.skipped == 1 and "skipping image" in caplog.text
    np.testing.assert_array_equal(batch.arrays["valid"], [1, 0, 1, 1])
    assert not batch.arrays["image"][1].any() and batch.arrays["image"][0].any()


def test_precise_bn_statistics_are_the_mean_of_the_batches_own(tiny, uninterrupted):
    cfg, _, task, train_idx, _ = tiny
    _, state = uninterrupted
    batches = list(Loader(task.sample, train_idx, 4, cfg.train.seed).iterate(5, 7))
    key = jax.random.key(3)
    stats = precise_batch_stats(state, batches, cfg.train.augment, batch_mesh(), key)
    # The stem's first BatchNorm, from its input as captured in each batch's train-mode pass.
    aug = cfg.train.augment

    @jax.jit
    def stem_conv(image, step):
        images = colour_jitter(jax.random.fold_in(key, step), to_input(image), aug.brightness, aug.contrast)
        _, out = state.apply_fn(state.variables, images, train=True, mutable=["batch_stats", "intermediates"],
                                capture_intermediates=True)
        return out["intermediates"]["ConvBN_0"]["Conv_0"]["__call__"][0]

    means, variances = [], []
    for b in batches:
        x = np.asarray(stem_conv(b.arrays["image"], b.step), np.float64)
        means.append(x.mean(axis=(0, 1, 2)))
        variances.append(x.var(axis=(0, 1, 2)))
    first = stats["ConvBN_0"]["BatchNorm_0"]
    np.testing.assert_allclose(first["mean"], np.mean(means, axis=0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(first["var"], np.mean(variances, axis=0), rtol=1e-4, atol=1e-6)
    assert jax.tree.structure(stats) == jax.tree.structure(state.batch_stats)
    assert not _same(stats, state.batch_stats)


def test_precise_bn_is_computed_once_and_stored_beside_the_checkpoints(tiny, uninterrupted, tmp_path, monkeypatch):
    cfg, _, task, train_idx, _ = tiny
    src, state = uninterrupted
    shutil.copytree(src, tmp_path, dirs_exist_ok=True)
    precise = dataclasses.replace(cfg.train, bn_stats_images=8)
    run = dataclasses.replace(cfg, train=precise)

    def resume(train_cfg):
        return train(task, train_cfg, train_idx, tmp_path, config=config_to_dict(run), resume=True, progress=False)

    first = resume(precise)  # the finished run resumes: no step, the statistics only
    assert (tmp_path / PRECISE_BN_FILE).exists()
    assert _same(first.params, state.params) and not _same(first.batch_stats, state.batch_stats)
    monkeypatch.setattr("jaxpose.train.loop.precise_batch_stats", lambda *a: pytest.fail("recomputed"))
    assert _same(resume(precise).batch_stats, first.batch_stats)
    assert _same(resume(cfg.train).batch_stats, state.batch_stats)  # 0: the running averages
    monkeypatch.undo()
    other = resume(dataclasses.replace(precise, bn_stats_images=4))  # another setting: recomputed
    assert not _same(other.batch_stats, first.batch_stats)


def test_loss_falls_when_overfitting_a_few_crops(tiny, tmp_path):
    cfg, _, task, train_idx, _ = tiny
    few = dataclasses.replace(task, sample=lambda i, rng: task.sample(i, None))  # no geometric jitter
    run = dataclasses.replace(cfg.train, epochs=40, checkpoint_every=1000, log_every=10)
    train(few, run, train_idx[:4], tmp_path, config=config_to_dict(cfg), progress=False)
    losses = [json.loads(line)["loss"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert losses[-1] < 0.5 * losses[0]


def test_the_ensemble_is_the_mean_of_its_models(tiny, uninterrupted):
    _, _, task, _, _ = tiny
    _, trained = uninterrupted
    folds = [trained.variables, init_variables(task.model, (1, 64, 64, 1), 1), init_variables(task.model, (1, 64, 64, 1), 2)]
    images = jax.random.uniform(jax.random.key(0), (2, 64, 64, 1), jnp.float32)
    got = jax.jit(lambda s, x: ensemble_heatmaps(task.model, s, x))(stack_variables(folds), images)
    apply = jax.jit(task.model.apply)
    loop = np.mean([apply(v, images) for v in folds], axis=0)
    np.testing.assert_allclose(got, loop, rtol=1e-5, atol=1e-7)


def test_prediction_maps_back_to_full_image_pixels(tiny, uninterrupted):
    cfg, ds, task, _, held = tiny
    _, trained = uninterrupted
    uv, conf, valid = predict_all(task, cfg, trained.variables, held, 4, 2)
    assert uv.shape == (len(held), 11, 2) and conf.shape == (len(held), 11) and valid.all()
    # Untrained-ish, but every prediction lies in its crop, i.e. near the satellite's box.
    boxes = task.truth.boxes[held]
    side = 1.25 * np.max(boxes[:, 2:] - boxes[:, :2], axis=1)
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    assert np.all(np.abs(uv - centre[:, None]) <= side[:, None, None] / 2 + 1e-3)


def test_a_short_last_batch_is_padded_and_compiles_nothing_new(tiny, uninterrupted):
    """6 images in batches of 4: the last batch of 2 is padded to 4 rows (the program compiled
    for the first batch), and the padding leaves the real rows' predictions as they are."""
    from jaxpose import compilation

    cfg, _, task, train_idx, held = tiny
    _, trained = uninterrupted
    images = np.concatenate([held, train_idx[:2]])
    stats = compilation.count_compilations()
    first = predict_all(task, cfg, trained.variables, images[:4], 4, 2)  # compiles for batches of 4
    before = stats.in_this_thread()
    padded = predict_all(task, cfg, trained.variables, images, 4, 2)
    assert stats.in_this_thread() == before
    assert [len(a) for a in padded] == [len(images)] * 3
    last = predict_all(task, cfg, trained.variables, images[4:], 2, 2)  # the last two unpadded
    for a, b, c in zip(first, last, padded):
        np.testing.assert_allclose(c, np.concatenate([a, b]), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("warmup", [0.0, 0.5])
def test_step_schedule_drops_at_the_configured_epochs(warmup):
    cfg = TrainConfig(epochs=6, lr=2e-3, lr_step_epochs=(3, 5), lr_factor=0.1, warmup_epochs=warmup)
    s = lr_schedule(cfg, 10)
    assert float(s(0)) == (0.0 if warmup else pytest.approx(2e-3))
    if warmup:
        assert float(s(2)) == pytest.approx(2e-3 * 2 / 5)
    # The drops stay at epochs 3 and 5 whatever the warm-up.
    assert [float(s(i)) for i in (29, 30, 49, 50)] == pytest.approx([2e-3, 2e-4, 2e-4, 2e-5])


def test_cosine_schedule_warms_up_then_decays_to_zero():
    cfg = TrainConfig(epochs=4, lr=1e-3, lr_schedule="cosine", warmup_epochs=1)
    s = lr_schedule(cfg, 10)
    values = np.array([float(s(i)) for i in range(41)])
    assert values[0] == 0.0 and values[10] == pytest.approx(1e-3)
    assert np.all(np.diff(values[:11]) > 0) and np.all(np.diff(values[10:]) < 0)
    assert values[25] == pytest.approx(0.5e-3, rel=1e-5) and values[40] == pytest.approx(0.0, abs=1e-12)


def test_a_field_added_since_the_checkpoint_at_its_default_is_no_difference():
    current = {"train": config_to_dict(Config())["train"]}
    older = {"train": {k: v for k, v in current["train"].items() if k != "warmup_epochs"}}
    assert config_differences(older, current) == []
    changed = {"train": {**current["train"], "warmup_epochs": 2.0}}
    assert config_differences(older, changed) == ["train.warmup_epochs: checkpoint has '<absent>', this run has 2.0"]


@pytest.mark.parametrize("key,value", [("recrop", 3), ("first_margin", 1.6), ("first_margin", [1.6, 1.15]),
                                       ("recrop_margin", 1.0), ("test_rotations", 4)])
def test_prediction_settings_do_not_block_a_resume(key, value):
    saved = {"heatmaps": config_to_dict(Config())["heatmaps"]}
    assert config_differences(saved, {"heatmaps": {**saved["heatmaps"], key: value}}) == []
    # A training setting of the same section still does.
    assert config_differences(saved, {"heatmaps": {**saved["heatmaps"], "sigma": 9.0}}) != []


def test_step_drops_inside_the_warm_up_all_apply_at_its_end():
    s = lr_schedule(TrainConfig(epochs=4, lr=1e-3, lr_step_epochs=(0.2, 0.4), lr_factor=0.1, warmup_epochs=1), 10)
    assert [float(s(i)) for i in (5, 10, 39)] == pytest.approx([5e-4, 1e-5, 1e-5])
    # Without a warm-up a cosine run starts at the full rate.
    assert float(lr_schedule(TrainConfig(epochs=4, lr=1e-3, lr_schedule="cosine"), 10)(0)) == pytest.approx(1e-3)


def test_training_draws_its_images_by_the_tasks_sampling_weights(tiny, tmp_path):
    cfg, ds, task, train_idx, _ = tiny
    seen = []

    def sample(i, rng):
        seen.append(i)
        return task.sample(i, rng)

    weights = np.zeros(len(ds))
    weights[train_idx[[2, 5]]] = [1.0, 3.0]  # over the dataset; the rest of the training images never drawn
    run = dataclasses.replace(cfg.train, epochs=1, checkpoint_every=1000)
    train(dataclasses.replace(task, sample=sample, weights=weights), run, train_idx, tmp_path,
          config=config_to_dict(cfg), progress=False)
    assert set(seen) <= {train_idx[2], train_idx[5]} and train_idx[5] in seen
    assert len(seen) == (len(train_idx) // run.batch_size) * run.batch_size  # one epoch's worth of samples
