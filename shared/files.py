"""Files written whole or not at all: a temp file in the same folder, fsynced, renamed into place.

A reader (or a process restarted after a crash or power cut) sees the old file or the new one,
never half of one. Every durable file the services write goes through here.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

__all__ = ["write_atomic", "write_bytes_atomic", "write_json_atomic", "save_npz_atomic"]


def write_atomic(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Call `write(file)` on a temp file beside `path`, fsync it, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: Path, data: bytes) -> None:
    write_atomic(path, lambda f: f.write(data))


def write_json_atomic(path: Path, obj: Any) -> None:
    """Indented, key-sorted JSON with a final newline."""
    text = json.dumps(obj, indent=2, sort_keys=True) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"))


def save_npz_atomic(path: Path, **arrays: npt.NDArray[Any]) -> None:
    """An uncompressed .npz."""
    write_atomic(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # stubs type **kwds as allow_pickle
