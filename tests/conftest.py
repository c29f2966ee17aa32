"""Fixtures shared by every test layer: small generated scenes (rendered once per session)."""

from __future__ import annotations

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
