"""The persistent compilation cache: its location from flags and environment, a second process
reading what the first compiled, and the compile counter."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from jaxpose import compilation

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "env, xdg, expected",
    [("off", None, None), ("OFF", None, None), ("/tmp/c", None, "/tmp/c"), (None, "/x", "/x/jaxpose/xla"), ("", "/x", "/x/jaxpose/xla")],
)
def test_default_cache_dir_from_the_environment(monkeypatch, env, xdg, expected):
    for name, value in ((compilation.ENV, env), ("XDG_CACHE_HOME", xdg)):
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, value)
    assert compilation.default_cache_dir() == expected


def _parse(argv):
    p = argparse.ArgumentParser()
    compilation.add_arguments(p)
    return p.parse_args(argv)


def test_flags_choose_the_folder_or_turn_the_cache_off(tmp_path, monkeypatch):
    monkeypatch.setenv(compilation.ENV, str(tmp_path / "from_env"))
    suite_cache = jax.config.jax_compilation_cache_dir  # conftest's, restored below
    try:
        assert compilation.configure(_parse(["--compile-cache", str(tmp_path / "flag")])) == str(tmp_path / "flag")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "flag")
        assert (tmp_path / "flag").is_dir()
        assert compilation.configure(_parse([])) == str(tmp_path / "from_env")
        assert compilation.configure(_parse(["--no-compile-cache"])) is None
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        compilation.enable_cache(suite_cache)
    with pytest.raises(SystemExit):
        _parse(["--compile-cache", "x", "--no-compile-cache"])


def test_entry_points_log_the_package_at_info_and_orbax_only_from_warning(monkeypatch):
    """Every command's logging (experiments.cli.parse_args): the package's own INFO records show,
    orbax's per-checkpoint INFO records (through absl) do not, its warnings do."""
    import logging

    from experiments import cli

    monkeypatch.setenv(compilation.ENV, jax.config.jax_compilation_cache_dir)  # the suite's cache
    root, absl = logging.getLogger(), logging.getLogger("absl")
    levels = root.level, absl.level
    try:
        # As in a command's process, where basicConfig sets the root logger to INFO (under
        # pytest the root already has handlers, so basicConfig leaves its level alone).
        root.setLevel(logging.INFO)
        absl.setLevel(logging.NOTSET)
        cli.parse_args(argparse.ArgumentParser(), [])
        assert logging.getLogger("jaxpose.train").isEnabledFor(logging.INFO)
        assert not absl.isEnabledFor(logging.INFO) and absl.isEnabledFor(logging.WARNING)
    finally:
        root.setLevel(levels[0])
        absl.setLevel(levels[1])


COUNTER_SCRIPT = """
import json
import jax, jax.numpy as jnp, numpy as np
from jaxpose import compilation
stats = compilation.count_compilations()
f, name = jax.jit(lambda x: jnp.sin(x) * 2.0), "jit(<lambda>)"
x7, x8 = np.ones(7), np.ones(8)  # NumPy inputs: nothing else compiles
before = stats.compiles
f(x7); f(x7)
first = (stats.compiles - before, stats.per_function.get(name, 0))
f(x8)  # a new shape compiles again
print(json.dumps({"first": first, "second": (stats.compiles - before, stats.per_function.get(name, 0)),
                  "summary": stats.summary()}))
"""


def test_counter_sees_each_new_compilation_once():
    # In a fresh process: the counter is process-wide, and the suite's other tests in the same
    # worker (threads, listeners) would make its totals theirs too.
    env = {**os.environ, "JAXPOSE_COMPILE_CACHE": "off"}
    out = subprocess.run([sys.executable, "-c", COUNTER_SCRIPT], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["first"] == [1, 1] and report["second"] == [2, 2], report
    assert "jit(<lambda>) x2" in report["summary"]


def test_each_thread_sees_its_own_compilations():
    """cv_fold trains two nets in two threads: each train loop's recompile check counts only
    the compilations of its own thread."""
    import threading

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxpose import compilation

    stats = compilation.count_compilations()
    here = stats.in_this_thread()
    seen = {}

    def elsewhere():
        before = stats.in_this_thread()
        jax.jit(lambda x: jnp.sin(x) * 3.25)(np.ones(7)).block_until_ready()  # a new program
        seen["after"], seen["before"] = stats.in_this_thread(), before

    thread = threading.Thread(target=elsewhere)
    thread.start()
    thread.join()
    assert seen["after"] > seen["before"]
    assert stats.in_this_thread() == here


SCRIPT = """
import json, sys
import jax, jax.numpy as jnp
from jaxpose import compilation
compilation.enable_cache(sys.argv[1], min_compile_seconds=0.0)
stats = compilation.count_compilations()
import numpy as np
jax.jit(lambda x: jnp.cumsum(jnp.tanh(x) @ x.T, axis=0))(np.ones((16, 16))).block_until_ready()
print(json.dumps({"hits": stats.cache_hits, "misses": stats.cache_misses}))
"""


def test_a_second_process_reads_the_first_ones_compilation(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}

    def run():
        out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    assert run() == {"hits": 0, "misses": 1}
    assert any(tmp_path.iterdir())
    assert run() == {"hits": 1, "misses": 0}
