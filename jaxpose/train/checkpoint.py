"""orbax checkpoints of the training state, with the run's config and data position.

A checkpoint directory holds ``<step>/state`` (params, BN statistics, optimiser state,
step) and ``<step>/meta`` (JSON: the config sections that determine the result and the
data position). Resuming with a config that differs in any of those fields is an error that
names the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from jaxpose.config import Config, config_to_dict
from jaxpose.errors import JaxposeInputError
from jaxpose.train.config import RUNTIME_FIELDS


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}; tuples become lists (as JSON reads them back)."""
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: list(tree) if isinstance(tree, tuple) else tree}


def _is_runtime(key: str) -> bool:
    """Whether a dotted config name is a runtime setting (RUNTIME_FIELDS, by its last part)."""
    return key.rsplit(".", 1)[-1] in RUNTIME_FIELDS


def runtime_settings(config: dict) -> dict[str, Any]:
    """The runtime settings (RUNTIME_FIELDS) of a config dict, by dotted name: those a run
    folder may change between runs, so its stages record the ones each ran with."""
    return {k: v for k, v in flatten(config).items() if _is_runtime(k)}


def config_differences(saved: dict, current: dict) -> list[str]:
    """The settings that differ. A field absent from ``saved`` and at its default in
    ``current`` is not a difference: it was added since, and defaults keep the old behaviour."""
    a, b = flatten(saved), flatten(current)
    defaults = flatten(config_to_dict(Config()))
    for k in set(b) - set(a):
        if k in defaults and b[k] == defaults[k]:
            a[k] = b[k]
    keys = sorted(set(a) | set(b))
    return [
        f"{k}: checkpoint has {a.get(k, '<absent>')!r}, this run has {b.get(k, '<absent>')!r}"
        for k in keys
        if not _is_runtime(k) and a.get(k) != b.get(k)
    ]


class Checkpoints:
    def __init__(self, directory: str | Path, every: int, keep: int):
        self.directory = Path(directory).absolute()
        self.every = every
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
            item_names=("state", "meta"),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, tree: dict, meta: dict, *, force: bool = False) -> None:
        if force or step % self.every == 0:
            self.manager.save(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)),
                force=force,
            )

    def restore(self, abstract_tree: dict, config: dict) -> tuple[dict, dict]:
        """The latest (tree, meta); ``abstract_tree`` gives structure, shapes and shardings."""
        step = self.latest_step()
        if step is None:
            raise JaxposeInputError(f"{self.directory}: no checkpoint to resume from")
        meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        diffs = config_differences(meta["config"], config)
        if diffs:
            raise JaxposeInputError(
                f"{self.directory}: cannot resume a checkpoint written with another config; " + "; ".join(diffs)
            )
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_tree)
        tree = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))["state"]
        return tree, meta

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
