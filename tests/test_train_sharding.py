"""Two-device data parallelism gives one device's loss and parameters.

The device count must be fixed before JAX starts, so the comparison runs in a subprocess
with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np, optax
    from jaxpose.data import open_split
    from jaxpose.data.synthetic import write_dataset
    from jaxpose.data.tango import TANGO_LANDMARKS
    from jaxpose.config import Config
    from jaxpose.train.config import HeatmapConfig, ModelConfig, TrainConfig
    from jaxpose.train.loader import Loader
    from jaxpose.train.loop import initial_state, make_train_step
    from jaxpose.train.sharding import batch_mesh, put_batch, put_replicated
    from jaxpose.train.state import TrainState
    from jaxpose.train.tasks import ground_truth, landmark_task

    root = sys.argv[1]
    write_dataset(root, n=12, seed=0, scale=0.1, progress=False)
    model = ModelConfig(width=8, stage1_planes=8, stage1_blocks=1, stage_modules=(1, 1), stage_blocks=(1, 1), head="quarter")
    cfg = Config(model=model, heatmaps=HeatmapConfig(input_size=64), train=TrainConfig(batch_size=4, lr_step_epochs=()))
    ds = open_split(root, "train")
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, ground_truth(ds, TANGO_LANDMARKS, 0.1))
    loader = Loader(task.sample, np.arange(8), 4, 0, workers=1)
    batches = [loader.build(s).arrays for s in range(2)]
    out = {"devices": len(jax.devices())}
    for n in (1, 2):
        mesh = batch_mesh(jax.devices()[:n])
        step = make_train_step(task, cfg.train.augment, mesh)
        state = put_replicated(initial_state(task, cfg.train, loader.steps_per_epoch), mesh)
        # Plain SGD at lr 1: a step's update is minus the gradient, so the gradients compare
        # (Adam's first steps are lr * sign(g), which float noise flips where g ~ 0).
        state = put_replicated(TrainState.create(task.model.apply, state.variables, optax.sgd(1.0)), mesh)
        key = put_replicated(jax.random.key(0), mesh)
        losses, params = [], [jax.tree.map(np.asarray, state.params)]
        for b in batches:
            arrays = put_batch(b, mesh)
            state, loss = step(state, arrays, key)
            losses.append(float(loss))
            params.append(jax.tree.map(np.asarray, state.params))
        out[n] = {
            "losses": losses,
            "shards": len(arrays["image"].sharding.device_set),
            "grads": [(a - b).ravel().tolist() for a, b in zip(jax.tree.leaves(params[0]), jax.tree.leaves(params[1]))],
            "bn": [np.asarray(x).tolist() for x in jax.tree.leaves(state.batch_stats)][:4],
        }
    print(json.dumps(out))
    """
)


def test_two_devices_equal_one(tmp_path):
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path / "data")], capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    one, two = out["1"], out["2"]
    assert out["devices"] == 2 and one["shards"] == 1 and two["shards"] == 2
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-5)
    assert one["losses"][1] != one["losses"][0]
    for a, b in zip(one["grads"], two["grads"]):
        assert np.linalg.norm(np.subtract(b, a)) <= 1e-4 * np.linalg.norm(a)
    for a, b in zip(one["bn"], two["bn"]):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-7)
