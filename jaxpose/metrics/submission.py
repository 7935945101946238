"""The Kelvins submission CSV: one row per image, no header, ``filename,q0,q1,q2,q3,x,y,z``."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxpose.errors import JaxposeInputError
from jaxpose.io import atomic_write_text


def write_submission(path: str | Path, filenames: Sequence[str], q: np.ndarray, t: np.ndarray) -> Path:
    """Write the rows atomically; ``q`` (n, 4) scalar first, ``t`` (n, 3) metres.

    Refuses non-finite poses rather than writing a file the challenge server would reject.
    """
    q, t = np.asarray(q, dtype=np.float64), np.asarray(t, dtype=np.float64)
    if q.shape != (len(filenames), 4) or t.shape != (len(filenames), 3):
        raise JaxposeInputError(
            f"{path}: need q ({len(filenames)}, 4) and t ({len(filenames)}, 3), got {q.shape} and {t.shape}"
        )
    bad = np.flatnonzero(~(np.isfinite(q).all(1) & np.isfinite(t).all(1)))
    if bad.size:
        raise JaxposeInputError(f"{path}: non-finite pose for {filenames[bad[0]]!r} ({bad.size} rows)")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for name, qi, ti in zip(filenames, q, t):
        writer.writerow([name, *(repr(float(v)) for v in qi), *(repr(float(v)) for v in ti)])
    return atomic_write_text(path, buf.getvalue())


def read_submission(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{filename: (q, t)}``; a malformed row is an error naming its line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise JaxposeInputError(f"{path}: cannot read submission ({e})") from e
    rows: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for line_no, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 8:
            raise JaxposeInputError(f"{path}:{line_no}: expected 8 columns filename,q0,q1,q2,q3,x,y,z, got {len(row)}")
        name = row[0].strip()
        try:
            values = np.array([float(v) for v in row[1:]])
        except ValueError:
            raise JaxposeInputError(f"{path}:{line_no} ({name}): pose values are not numbers") from None
        if not np.all(np.isfinite(values)):
            raise JaxposeInputError(f"{path}:{line_no} ({name}): non-finite pose values")
        if name in rows:
            raise JaxposeInputError(f"{path}:{line_no}: {name!r} appears twice")
        q = values[:4]
        if not np.linalg.norm(q) > 0:
            raise JaxposeInputError(f"{path}:{line_no} ({name}): zero quaternion")
        rows[name] = (q / np.linalg.norm(q), values[4:])
    return rows
