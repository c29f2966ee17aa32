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

__all__ = ["fsync_dir", "write_atomic", "write_bytes_atomic", "write_json_atomic", "save_npz_atomic"]


def fsync_dir(path: Path) -> None:
    """fsync the folder `path`: a rename or a new entry in it then survives a power cut too."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Callable[[IO[bytes]], object], *, sync_dir: bool = False) -> None:
    """Call `write(file)` on a temp file beside `path`, fsync it, then rename it onto `path`.

    `sync_dir` also fsyncs the folder, so that once this returns a power cut cannot bring the
    old file back (a record others were told about, such as a registry alias).
    """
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
    if sync_dir:
        fsync_dir(path.parent)


def write_bytes_atomic(path: Path, data: bytes, *, sync_dir: bool = False) -> None:
    write_atomic(path, lambda f: f.write(data), sync_dir=sync_dir)


def write_json_atomic(path: Path, obj: Any, *, sync_dir: bool = False) -> None:
    """Indented, key-sorted JSON with a final newline."""
    text = json.dumps(obj, indent=2, sort_keys=True) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"), sync_dir=sync_dir)


def save_npz_atomic(path: Path, **arrays: npt.NDArray[Any]) -> None:
    """An uncompressed .npz."""
    write_atomic(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # stubs type **kwds as allow_pickle
