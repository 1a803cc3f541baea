"""Atomic writes: a file is complete under its name or absent, never half-written.

Every writer of the project writes to a temporary name beside the target and renames it onto the
target only once the write has finished (a rename within one folder is atomic on POSIX); on an
error the temporary file is removed. Readers, resumes and the journal can therefore trust any
file that exists under its final name.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def temp_path(path: Path, keep_suffix: bool = False) -> Path:
    """The temporary name a write of ``path`` goes to: ``name.tmp``, or ``stem.tmp.suffix`` for
    writers that pick the format from the suffix (OpenCV, matplotlib)."""
    return path.with_name(f"{path.stem}.tmp{path.suffix}" if keep_suffix else f"{path.name}.tmp")


@contextlib.contextmanager
def atomic_path(path, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write ``path`` through; renamed onto ``path`` when the block
    ends normally, removed when it raises."""
    path = Path(path)
    tmp = temp_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def write_json_atomic(path, obj, indent: int | None = 1) -> None:
    """``obj`` as JSON (NumPy scalars and arrays allowed; NaN and Inf refused)."""
    write_text_atomic(
        path, json.dumps(obj, indent=indent, sort_keys=False, allow_nan=False, default=_json_default) + "\n"
    )


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
