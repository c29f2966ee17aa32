"""`shared.files`: a file is replaced whole or not at all."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

import pytest

from shared.files import write_atomic, write_json_atomic


@pytest.mark.parametrize("sync_dir", [False, True])
def test_json_replaces_the_file(tmp_path: Path, sync_dir: bool) -> None:
    path = tmp_path / "sub" / "a.json"
    write_json_atomic(path, {"b": 1, "a": 2}, sync_dir=sync_dir)
    write_json_atomic(path, {"c": 3}, sync_dir=sync_dir)

    assert path.read_text(encoding="utf-8") == json.dumps({"c": 3}, indent=2) + "\n"
    assert [p.name for p in path.parent.iterdir()] == ["a.json"]


def test_a_failed_write_keeps_the_old_file_and_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "a.bin"
    path.write_bytes(b"old")

    def half_then_fail(f: IO[bytes]) -> None:
        f.write(b"ne")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(path, half_then_fail)

    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]
