"""Resumable multi-stage jobs: each stage writes its outputs into the run folder and is
marked done in ``stages.json`` only after they are all on disk, so a rerun after a crash or
a kill skips the finished stages and redoes at most the one that was interrupted.

A stage is a function returning a JSON-able summary; its large outputs (arrays, models)
are written by the stage itself, atomically, under ``run_dir``.

Several processes (a multi-process run, ``run_dir`` on a shared file system): the writer
(process 0) runs each stage and records it; the others run only the stages marked
``everywhere`` (those that train together), then every process waits at ``sync`` so the
others read what the writer wrote.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Callable

from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write_json

log = logging.getLogger(__name__)


class StageRunner:
    """Runs named stages in order, skipping those recorded as done."""

    def __init__(
        self,
        run_dir: str | Path,
        stage_names: list[str],
        *,
        echo: Callable[[str], None] = print,
        writer: bool = True,
        sync: Callable[[str], None] | None = None,
        settings: dict | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / "stages.json"
        self.names = list(stage_names)
        self.echo = echo
        self.writer = writer
        self.sync = sync
        self.settings = settings  # recorded with each stage run (the settings that may change between runs)
        self.record = self._read()

    def _read(self) -> dict:
        if not self.path.exists():
            return {}
        try:
            record = json.loads(self.path.read_text())
        except json.JSONDecodeError as e:
            raise JaxposeInputError(f"{self.path}: malformed stage record ({e}); delete it to start over") from e
        if not isinstance(record, dict):
            raise JaxposeInputError(f"{self.path}: malformed stage record; delete it to start over")
        return record

    def done(self, name: str) -> bool:
        return name in self.record

    def summary(self, name: str) -> dict:
        return self.record[name]["summary"]

    def timings(self) -> dict[str, float]:
        return {k: v["seconds"] for k, v in self.record.items()}

    def run(self, name: str, fn: Callable[[], dict], *, everywhere: bool = False) -> dict:
        """``fn()`` unless ``name`` is already done; returns the stage's summary. ``everywhere``:
        every process runs it (not only the writer)."""
        k = self.names.index(name) + 1
        if self.done(name):
            self.echo(f"[{k}/{len(self.names)}] {name}: done earlier ({self.record[name]['seconds']:.1f} s), skipped")
            return self.summary(name)
        self.echo(f"[{k}/{len(self.names)}] {name} ...")
        start = time.perf_counter()
        summary = (fn() or {}) if self.writer or everywhere else None
        seconds = time.perf_counter() - start
        if self.writer:
            self.record[name] = {"seconds": seconds, "summary": summary,
                                 **({"settings": self.settings} if self.settings is not None else {})}
            atomic_write_json(self.path, self.record)
        if self.sync is not None:
            self.sync(name)
            if not self.writer:
                self.record = self._read()
                summary = self.summary(name)
        self.echo(f"[{k}/{len(self.names)}] {name}: {seconds:.1f} s")
        return summary
