"""XLA compilation across runs: JAX's persistent compilation cache, and a count of what was
compiled (so a recompile in a loop shows in the log, and a warm cache shows as hits).

Every command takes ``--compile-cache DIR`` / ``--no-compile-cache``; the default location is
``$JAXPOSE_COMPILE_CACHE`` if set (``off`` disables the cache), else
``$XDG_CACHE_HOME/jaxpose/xla`` (``~/.cache/jaxpose/xla``). JAX keys each entry on the
computation, the XLA flags, the backend and the jax / jaxlib versions, so a stale entry is
never used: a changed model or setting just compiles again.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import logging
import os
import threading
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

logger = logging.getLogger(__name__)

ENV = "JAXPOSE_COMPILE_CACHE"
OFF = "off"
# Computations that compile faster than this are not written: reading a tiny entry back costs
# about as much, and the cache would fill with the small helpers every command jits.
MIN_COMPILE_SECONDS = 0.5

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_CACHE_MISS = "/jax/compilation_cache/cache_misses"


def default_cache_dir() -> str | None:
    """The cache folder when no flag is given: ``$JAXPOSE_COMPILE_CACHE`` (``off``: None), else
    the user's cache folder."""
    env = os.environ.get(ENV)
    if env is not None and env.strip():
        return None if env.strip().lower() == OFF else env
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "jaxpose" / "xla")


def enable_cache(directory: str | Path | None, min_compile_seconds: float = MIN_COMPILE_SECONDS) -> None:
    """Use the persistent cache in ``directory`` (created if missing) for computations that
    take ``min_compile_seconds`` or more to compile; None turns it off."""
    if directory is not None:
        directory = Path(directory).expanduser()
        directory.mkdir(parents=True, exist_ok=True)
        directory = str(directory)
    # JAX opens the cache once per process: a command run after another (tests, cv_fold's
    # stages) must reopen it to switch folders.
    if jax.config.jax_compilation_cache_dir not in (None, directory):
        compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", directory)
    if directory is None:
        return
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_seconds)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


@dataclasses.dataclass
class CompileStats:
    """Backend compilations of this process (cache hits included: JAX times those too) and
    the persistent cache's hits and misses, per function name."""

    compiles: int = 0
    seconds: float = 0.0
    cache_hits: int = 0
    cache_misses: int = 0
    per_function: dict[str, int] = dataclasses.field(default_factory=dict)
    # JAX compiles in the thread that calls: two trainings in two threads see their own.
    per_thread: dict[int, int] = dataclasses.field(default_factory=dict)

    def in_this_thread(self) -> int:
        """Compilations made by the calling thread."""
        return self.per_thread.get(threading.get_ident(), 0)

    def summary(self) -> str:
        top = sorted(self.per_function.items(), key=lambda kv: -kv[1])[:5]
        names = ", ".join(f"{k} x{v}" for k, v in top)
        return (
            f"{self.compiles} XLA compilations ({self.seconds:.1f} s; persistent cache "
            f"{self.cache_hits} hits, {self.cache_misses} misses){'; most: ' + names if names else ''}"
        )


STATS = CompileStats()
_lock = threading.Lock()
_listening = False
_summary_at_exit = False


def _on_duration(event: str, duration: float, **kwargs) -> None:
    if event != _BACKEND_COMPILE:
        return
    with _lock:
        STATS.compiles += 1
        STATS.seconds += duration
        name = str(kwargs.get("fun_name", "?"))
        STATS.per_function[name] = STATS.per_function.get(name, 0) + 1
        thread = threading.get_ident()
        STATS.per_thread[thread] = STATS.per_thread.get(thread, 0) + 1


def _on_event(event: str, **kwargs) -> None:
    with _lock:
        if event == _CACHE_HIT:
            STATS.cache_hits += 1
        elif event == _CACHE_MISS:
            STATS.cache_misses += 1


def count_compilations() -> CompileStats:
    """Start counting into ``STATS`` (idempotent) and return it."""
    global _listening
    if not _listening:
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _listening = True
    return STATS


def _log_summary() -> None:
    # At exit a handler's stream may be closed already (pytest's capture): then nothing is
    # printed, rather than logging's "--- Logging error ---" traceback.
    raise_exceptions, logging.raiseExceptions = logging.raiseExceptions, False
    try:
        logger.info("%s", STATS.summary())
    finally:
        logging.raiseExceptions = raise_exceptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--compile-cache`` / ``--no-compile-cache`` flags."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--compile-cache", default=None, metavar="DIR",
        help=f"persistent XLA compilation cache (default: ${ENV}, else ~/.cache/jaxpose/xla)",
    )
    group.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh")


def configure(args: argparse.Namespace) -> str | None:
    """Apply the parsed flags: the cache and the compile counter, both logged (the counts when
    the process ends); the folder or None."""
    global _summary_at_exit
    directory = None if args.no_compile_cache else (args.compile_cache or default_cache_dir())
    enable_cache(directory)
    count_compilations()
    logger.info("XLA compilation cache: %s", directory or "off")
    if not _summary_at_exit:
        atexit.register(_log_summary)
        _summary_at_exit = True
    return directory
