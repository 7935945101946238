"""Atomic file writes: a killed job leaves either the old file or the new one, never half."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from jaxpose.errors import JaxposeInputError


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path in the same folder, then rename it to ``path``.

    The temporary name keeps the suffix, so writers that pick a format from it
    (``np.savez``, ``cv2.imwrite``) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates the file 0600; give the result the permissions a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def read_json(path: str | Path, what: str) -> Any:
    """Parsed JSON of ``path``; unreadable or malformed files are errors naming the file."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise JaxposeInputError(f"{path}: cannot read {what} ({e})") from e
    except json.JSONDecodeError as e:
        raise JaxposeInputError(f"{path}: malformed JSON ({e})") from e
