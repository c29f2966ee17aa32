"""configure_logging (JSON lines / compact) and the thread budget: process-wide setup helpers."""

from __future__ import annotations

import io
import json
import logging
import os
from collections.abc import Iterator

import cv2
import pytest

from shared.logging_setup import configure_logging
from shared.threads import THREAD_ENV_VARS, apply_thread_budget, ort_session_options


@pytest.fixture
def restore_root() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def test_json_lines_carry_service_and_extras(restore_root: None) -> None:
    out = io.StringIO()
    configure_logging("grasp", json=True, stream=out)
    log = logging.getLogger("services.grasp.test")
    log.info("plan %s chosen", "p1", extra={"cycle_id": "c42", "leaf_id": 3})
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("failed")
    first, second = (json.loads(line) for line in out.getvalue().splitlines())
    assert first["service"] == "grasp" and first["level"] == "INFO"
    assert first["logger"] == "services.grasp.test"
    assert first["message"] == "plan p1 chosen"
    assert first["cycle_id"] == "c42" and first["leaf_id"] == 3
    assert first["ts"].endswith("+00:00")
    assert "ValueError: boom" in second["exc"]


def test_compact_format_and_reconfigure(restore_root: None) -> None:
    out = io.StringIO()
    configure_logging("motion", json=True, stream=io.StringIO())
    configure_logging("motion", json=False, level="debug", stream=out)  # replaces, not adds
    ours = [h for h in logging.getLogger().handlers if getattr(h, "_leafgrasp_handler", False)]
    assert len(ours) == 1
    logging.getLogger("x").debug("moved to %d", 5, extra={"cycle_id": "c1"})
    line = out.getvalue().strip()
    assert " D motion x: moved to 5 cycle_id=c1" in line


def test_thread_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in THREAD_ENV_VARS:
        monkeypatch.setenv(var, "unset")  # recorded, so the budget does not leak into other tests
    before = cv2.getNumThreads()
    try:
        assert apply_thread_budget(1) == 1
        assert all(os.environ[v] == "1" for v in THREAD_ENV_VARS)
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(before)
    opts = ort_session_options(2)
    assert opts.intra_op_num_threads == 2 and opts.inter_op_num_threads == 1
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    with pytest.raises(ValueError):
        apply_thread_budget(0)
