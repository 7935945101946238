"""The persistent compilation cache: its location from flags and environment, a second process
reading what the first compiled, and the compile counter."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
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
    try:
        assert compilation.configure(_parse(["--compile-cache", str(tmp_path / "flag")])) == str(tmp_path / "flag")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "flag")
        assert (tmp_path / "flag").is_dir()
        assert compilation.configure(_parse([])) == str(tmp_path / "from_env")
        assert compilation.configure(_parse(["--no-compile-cache"])) is None
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        compilation.enable_cache(None)
    with pytest.raises(SystemExit):
        _parse(["--compile-cache", "x", "--no-compile-cache"])


def _counted_fn(x):
    return jnp.sin(x) * 3.0 + 1.0


def test_counter_sees_each_new_compilation_once():
    stats = compilation.count_compilations()
    f, name = jax.jit(_counted_fn), "jit(_counted_fn)"
    x7, x8 = np.ones(7), np.ones(8)  # NumPy inputs: nothing else compiles
    # Other threads of the process (an earlier test's checkpoint writer, say) may compile
    # meanwhile: the total grows by at least this function's compilations.
    before = stats.compiles
    f(x7)
    f(x7)
    assert stats.per_function[name] == 1 and stats.compiles >= before + 1
    f(x8)  # a new shape compiles again
    assert stats.per_function[name] == 2 and stats.compiles >= before + 2
    assert f"{name} x2" in stats.summary()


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
