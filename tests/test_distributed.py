"""Two CPU processes on JAX's distributed runtime (127.0.0.1, a free port) train like one.

Each process has one CPU device; the global batch of 4 is split 2 + 2 over the processes.
The same training in one process over two host devices gives the same parameters (and two
devices train like one: tests/test_train_sharding.py). Killing one of the two processes ends the other with an error, not a hang.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from jaxpose.data.synthetic import write_dataset

ROOT = Path(__file__).resolve().parents[1]

WORKER = textwrap.dedent(
    """
    import argparse, json, sys
    import numpy as np
    from jaxpose import distributed
    port, n, rank, data, out, epochs = sys.argv[1:7]
    n, rank = int(n), int(rank)
    distributed.initialize(argparse.Namespace(
        distributed=n > 1, coordinator=f"127.0.0.1:{port}" if n > 1 else None,
        num_processes=n if n > 1 else None, process_id=rank if n > 1 else None,
        init_timeout=60, heartbeat_timeout=5, barrier_timeout=60))
    import jax
    from jaxpose import compilation
    # The suite's shared cache: the kill test's processes reuse the first test's compilation.
    compilation.enable_cache(compilation.default_cache_dir())
    from jaxpose.config import Config
    from jaxpose.data import open_split
    from jaxpose.data.tango import TANGO_LANDMARKS
    from jaxpose.train.config import HeatmapConfig, ModelConfig, TrainConfig
    from jaxpose.train.loop import train
    from jaxpose.train.tasks import ground_truth, landmark_task

    model = ModelConfig(width=8, stem_channels=8, stage1_planes=8, stage1_blocks=1, stage_modules=(1,),
                        stage_blocks=(1,), head="quarter")
    run = TrainConfig(batch_size=4, epochs=int(epochs), lr_step_epochs=(), workers=1, prefetch=1,
                      checkpoint_every=2, log_every=1)
    cfg = Config(model=model, heatmaps=HeatmapConfig(input_size=32), train=run)
    ds = open_split(data, "train")
    task = landmark_task(ds, TANGO_LANDMARKS, cfg, ground_truth(ds, TANGO_LANDMARKS, 0.1))
    state = train(task, run, np.arange(8), out, config={"test": 1}, progress=False)
    leaves = [np.asarray(x).ravel() for x in jax.tree.leaves(state.params)]
    if distributed.is_writer():
        np.save(f"{out}/params.npy", np.concatenate(leaves))
    print(json.dumps({"process": jax.process_index(), "processes": jax.process_count(),
                      "devices": jax.device_count(), "step": int(state.step)}))
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(rank: int, n: int, port: int, data: Path, out: Path, epochs: int, devices: int = 1) -> subprocess.Popen:
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}",
        "PYTHONPATH": str(ROOT),
    }
    out.mkdir(parents=True, exist_ok=True)
    # Files, not pipes: a process blocked on a full pipe would stall the other at a collective.
    with open(out / f"stdout{rank}", "w") as stdout, open(out / f"stderr{rank}", "w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(port), str(n), str(rank), str(data), str(out), str(epochs)],
            stdout=stdout, stderr=stderr, text=True, env=env,
        )
    proc.files = out / f"stdout{rank}", out / f"stderr{rank}"
    return proc


def _finish(proc: subprocess.Popen, timeout: float = 600) -> tuple[int, str, str]:
    proc.wait(timeout=timeout)
    return (proc.returncode, *(f.read_text() for f in proc.files))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist") / "data"
    write_dataset(root, n=12, seed=0, scale=0.1, progress=False)
    return root


def test_two_processes_train_like_one(data, tmp_path):
    port = _free_port()
    procs = [_start(r, 2, port, data, tmp_path / "two", epochs=2) for r in range(2)]
    # Reference: one process over two host devices (the same split).
    ref = _start(0, 1, 0, data, tmp_path / "one", epochs=2, devices=2)
    results = [_finish(p) for p in procs]
    for rc, _, err in results:
        assert rc == 0, err[-3000:]
    for rank, (_, out, err) in enumerate(results):
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary == {"process": rank, "processes": 2, "devices": 2, "step": 4}
        assert f"process {rank}/2" in err  # every process logs where it is
    assert "landmarks: step 4/4" in results[1][2]  # the second process logs its progress
    rc, _, err = _finish(ref)
    assert rc == 0, err[-3000:]
    def losses(run):
        return [json.loads(line)["loss"] for line in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]

    two = np.load(tmp_path / "two" / "params.npy")
    np.testing.assert_allclose(losses("two"), losses("one"), rtol=1e-5)
    # Adam moves each parameter by ~lr = 1e-3 a step whatever its gradient's size, so float
    # noise in tiny gradients shows at ~1e-6 (measured: 2.9e-6 at most against one process on
    # two devices); another batch split would differ by ~1e-3.
    np.testing.assert_allclose(two, np.load(tmp_path / "one" / "params.npy"), rtol=1e-4, atol=1e-5)
    assert len(set(losses("two"))) == 4  # the steps changed the parameters
    # Process 0 alone wrote the metrics (one line per step) and the checkpoints (steps 2, 4).
    lines = (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2, 3, 4]
    assert sorted(p.name for p in (tmp_path / "two" / "checkpoints").iterdir() if p.name.isdigit()) == ["2", "4"]


def test_killing_one_process_ends_the_other(data, tmp_path):
    port = _free_port()
    procs = [_start(r, 2, port, data, tmp_path / "run", epochs=10_000) for r in range(2)]
    # Wait until both train (process 1 logs its steps), then kill process 1.
    deadline = time.monotonic() + 600
    while "step 3/" not in procs[1].files[1].read_text():
        assert time.monotonic() < deadline and procs[1].poll() is None, procs[1].files[1].read_text()[-3000:]
        time.sleep(0.2)
    procs[1].send_signal(signal.SIGKILL)
    procs[1].wait()
    t0 = time.monotonic()
    rc, _, err = _finish(procs[0], timeout=120)  # no hang: the heartbeat timeout is 5 s
    assert rc != 0 and time.monotonic() - t0 < 120
    assert "heartbeat" in err  # the coordination service's message: task 1 stopped sending heartbeats
