"""Accuracy is checked in float64; tests that check float32 behaviour ask for it explicitly.

The suite compiles the same computations in many tests and in both xdist workers (the tiny
nets' train steps, SA-LMPE on the same shapes), so it shares one persistent compilation cache
per run, in a temporary folder that the run removes at its end: the user's own cache is never
touched. Commands run in-process and subprocesses find it through $JAXPOSE_COMPILE_CACHE
(test_compilation points its own tests at other folders)."""

import os
import shutil
import tempfile

import pytest

# XLA's CPU backend without LLVM's optimisation passes, and with its loop emitters instead of
# the MLIR fusion emitters: the suite's time is mostly compiling programs that then run a few
# times on tiny shapes (the level: 4 min 20 s against 6 min 30 s, docs/results.md, "2026-12-17
# 01:08"; the emitters: a third less CPU, "2026-12-22 17:00"; one test needs the users'
# emitters and runs in a subprocess without them, tests/test_cv_fold.py). With them, the
# fast-compile preset, LLVM's expensive passes off and the LLVM module compiled in one part:
# the suite 0.80-1.00x as long in four back-to-back pairs ("2026-12-25 17:00").
# JAXPOSE_TEST_XLA_OPT=default runs the suite with the compiler users get. Set before JAX
# starts its backend (and only if the level is not set already: xdist's workers inherit the
# controller's); subprocesses inherit it, and the tests that set XLA_FLAGS for them add to it.
_flags = os.environ.get("XLA_FLAGS", "")
if os.environ.get("JAXPOSE_TEST_XLA_OPT") != "default" and "--xla_backend_optimization_level" not in _flags:
    os.environ["XLA_FLAGS"] = " ".join([
        _flags, "--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false",
        "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE", "--xla_llvm_disable_expensive_passes=true",
        "--xla_cpu_parallel_codegen_split_count=1",
    ]).strip()

import jax  # noqa: E402

from jaxpose import compilation
from jaxpose.models import conv

jax.config.update("jax_enable_x64", True)

# Made by the process that starts the run (xdist's controller, or the only process); its
# workers inherit the variable, hence the folder.
_SHARED = "JAXPOSE_TEST_XLA_CACHE"
_OWNER = _SHARED not in os.environ
if _OWNER:
    os.environ[_SHARED] = tempfile.mkdtemp(prefix="jaxpose-test-xla-")
os.environ[compilation.ENV] = os.environ[_SHARED]
compilation.enable_cache(os.environ[_SHARED])


def pytest_sessionfinish(session, exitstatus):
    if _OWNER:
        shutil.rmtree(os.environ[_SHARED], ignore_errors=True)


_use_stored = conv.use_stored


@pytest.fixture(autouse=True, scope="module")
def _tiny_nets_fuse_block_outputs(request):
    """In-process tests run ``model.block_outputs: auto`` as XLA's fusion: the stored outputs'
    loops add compile time to every tiny net and gain nothing at these sizes (the whole suite
    294 s stored against 267 s fused, back to back, 2 cores). tests/test_models_conv.py checks
    the stored path itself against the fused one (values, gradients, batch statistics), and
    the tests that run commands in subprocesses (test_distributed, ...) run the real default.
    An unknown mode is still an error. Module-scoped, so that it is in place before the
    modules' own fixtures train their nets (an autouse fixture comes first in its scope)."""
    if request.module.__name__.endswith("test_models_conv"):
        yield
        return
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(conv, "use_stored", lambda mode: _use_stored(mode) and mode == "stored")
        yield


# The files that take longest (docs/results.md, "2026-12-17 18:50"), longest first. xdist's
# workers take whole files (--dist loadfile) in collection order, so a long file collected
# last is left running on one worker while the other idles; the rest keep their own order.
_LONGEST_FIRST = (
    "test_ablate_pose", "test_cv_fold", "test_pose_salmpe", "test_distributed", "test_refine_cli",
    "test_train_loop", "test_models_hrnet", "test_train_cli", "test_pose_lmpe", "test_pose_sharded",
    "test_tasks", "test_train_sharding", "test_models_conv",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: each file keeps its order
