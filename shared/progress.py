"""Progress bars for long commands (`sim scenes`, `train`, `bench`): tqdm on stderr, switched off
by itself when stderr is not a terminal (CI logs, pipes, files keep only the commands' own lines)."""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

__all__ = ["progress_bar"]


def progress_bar(total: int, desc: str, *, unit: str = "scene", file: TextIO | None = None) -> tqdm:  # type: ignore[type-arg]
    """A bar over `total` steps; ``bar.write(line)`` prints a line without breaking it.

    ``disable=None`` is tqdm's own "only on a TTY" test, applied to `file` (stderr by default)."""
    return tqdm(total=total, desc=desc, unit=unit, file=file if file is not None else sys.stderr, disable=None,
                dynamic_ncols=True, leave=True)
