"""Fixtures shared by every test layer: small generated scenes (rendered once per session), and
the CPU hog the whole suite runs beside.

The hog is one busy-loop process for the whole session (pinned to the last core where the OS
allows): a gantry computer running six services has bad minutes, and a test that passes only on
an idle machine waits on a fixed time somewhere instead of a condition or a measured budget.
``LEAFGRASP_TEST_HOG=0`` runs without it (a profile, a quick local loop); CI runs with it.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

import pytest

from services.sim.scenes import DEFAULT_CALIBRATION, GeneratedScene, generate_scene

# Half the production resolution keeps the suite fast; the pipeline is resolution-independent.
SMALL_CALIBRATION = DEFAULT_CALIBRATION.scaled(0.5)


@pytest.fixture(scope="session")
def small_scenes() -> list[GeneratedScene]:
    return [generate_scene(seed, None, SMALL_CALIBRATION) for seed in (9001, 9002, 9003)]


@pytest.fixture(scope="session")
def full_scene() -> GeneratedScene:
    return generate_scene(9010, "medium")


_HOG: subprocess.Popen[bytes] | None = None


def _hog_wanted() -> bool:
    return os.environ.get("LEAFGRASP_TEST_HOG", "1").strip().lower() not in ("0", "false", "no", "off", "")


def pytest_sessionstart(session: pytest.Session) -> None:
    global _HOG
    if not _hog_wanted() or _HOG is not None:
        return
    _HOG = subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) > 1:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(_HOG.pid, {cpus[-1]})


def pytest_report_header(config: pytest.Config) -> str:
    if _HOG is None:
        return "load: no CPU hog (LEAFGRASP_TEST_HOG=0)"
    return f"load: one busy-loop process beside the suite (pid {_HOG.pid}; LEAFGRASP_TEST_HOG=0 turns it off)"


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    global _HOG
    hog, _HOG = _HOG, None
    if hog is not None:
        hog.kill()
        hog.wait()
