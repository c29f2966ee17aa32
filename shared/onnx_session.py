"""Opening an ONNX model file with onnxruntime under a thread budget, with errors that name the file."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from shared.errors import ModelError
from shared.threads import ort_session_options

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["open_onnx_session"]


def open_onnx_session(path: Path | None, threads: int, what: str, setting: str) -> onnxruntime.InferenceSession:
    """A CPU InferenceSession for `path`; ModelError (naming `what` and the file) when it is unusable."""
    import onnxruntime as ort

    if path is None:
        raise ModelError(f"{what} needs {setting}", code="model_missing")
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{what} model {path} does not exist", code="model_missing")
    try:
        return ort.InferenceSession(str(path), ort_session_options(threads), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
        raise ModelError(f"{what} model {path} cannot be loaded: {exc}", code="model_malformed") from exc
