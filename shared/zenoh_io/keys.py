"""The Zenoh key space (DESIGN.md "Zenoh key space"): every key LeafGrasp uses is built here.

Per-gantry keys live under ``leafgrasp/<gantry_id>/`` (`Topic`), site-wide ones under
``leafgrasp/site/`` (`SiteTopic`); liveliness tokens under ``leafgrasp/<gantry_id>/alive/<service>``,
and the claims a starting service stakes on its gantry id under ``leafgrasp/<gantry_id>/claim/<service>/<rank>``.
No other module spells a key.
"""

from __future__ import annotations

import re
from enum import StrEnum
from typing import Final

__all__ = [
    "ROOT",
    "SITE",
    "SiteTopic",
    "Topic",
    "alive_key",
    "alive_pattern",
    "claim_key",
    "claim_pattern",
    "has_wildcard",
    "key_for",
    "parse_alive_key",
    "site_key",
    "every_gantry",
    "http_key",
]

ROOT: Final = "leafgrasp"
SITE: Final = "site"
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_\-.]+$")
_GANTRY_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class Topic(StrEnum):
    """Per-gantry keys, relative to ``leafgrasp/<gantry_id>/``."""

    PERCEPTION_FRAME = "perception/frame"
    PERCEPTION_SCENE = "perception/scene"
    PERCEPTION_CAPTURE = "perception/capture"  # queryable: grab, perceive, publish; replies the scene header
    GRASP_PLAN = "grasp/plan"
    GRASP_PLAN_REQUEST = "grasp/plan_request"  # queryable: the plan of one published scene
    GRASP_OUTCOME = "grasp/outcome"  # queryable: confirmed outcome delivery (answers once stored)
    GRASP_SAMPLES = "grasp/samples"  # queryable: logged samples after a cursor
    GRASP_SAMPLES_ACK = "grasp/samples/ack"  # the trainer's cursor, so grasp may prune
    GRASP_MODEL = "grasp/model"
    MOTION_STATE = "motion/state"
    MOTION_OUTCOME = "motion/outcome"
    MOTION_ESTOP = "motion/estop"
    MOTION_ESTOP_RESULT = "motion/estop/result"  # what every e-stop did, device by device (EstopReport)


class SiteTopic(StrEnum):
    """Site-wide keys, relative to ``leafgrasp/site/``."""

    MODELS_GRASPCNN = "models/graspcnn"
    MODELS_GRASPCNN_LATEST = "models/graspcnn/latest"


def _check_path(path: str) -> str:
    chunks = path.split("/")
    if not path or not all(_CHUNK_RE.match(c) for c in chunks):
        raise ValueError(f"key path must be '/'-separated plain chunks (no wildcards), got {path!r}")
    return path


def _check_gantry(gantry_id: str) -> str:
    if not _GANTRY_RE.match(gantry_id) or gantry_id == SITE:
        raise ValueError(f"gantry id must be a plain key chunk other than 'site', got {gantry_id!r}")
    return gantry_id


def key_for(gantry_id: str, topic: str) -> str:
    """``leafgrasp/<gantry_id>/<topic>``, e.g. ``key_for("g1", Topic.PERCEPTION_SCENE)``."""
    return f"{ROOT}/{_check_gantry(gantry_id)}/{_check_path(str(topic))}"


def site_key(topic: str) -> str:
    """``leafgrasp/site/<topic>``, e.g. ``site_key(SiteTopic.MODELS_GRASPCNN)``."""
    return f"{ROOT}/{SITE}/{_check_path(str(topic))}"


def alive_key(gantry_id: str, service: str) -> str:
    """The liveliness token key of one service: ``leafgrasp/<g>/alive/<service>``."""
    return key_for(gantry_id, f"alive/{_check_path(service)}")


def alive_pattern(gantry_id: str | None = None, service: str | None = None) -> str:
    """Liveliness tokens of one gantry's services (every gantry's when `gantry_id` is None), of
    every service or only of `service`."""
    gantry = "*" if gantry_id is None else _check_gantry(gantry_id)
    return f"{ROOT}/{gantry}/alive/{'*' if service is None else _check_path(service)}"


def claim_key(gantry_id: str, service: str, rank: str) -> str:
    """The liveliness token one starting instance of `service` stakes on `gantry_id`:
    ``leafgrasp/<g>/claim/<service>/<rank>`` (`rank`: a plain chunk that orders the instances)."""
    return key_for(gantry_id, f"claim/{_check_path(service)}/{_check_path(rank)}")


def claim_pattern(gantry_id: str, service: str) -> str:
    """Every instance's claim on `gantry_id` for `service`: ``leafgrasp/<g>/claim/<service>/*``."""
    return f"{ROOT}/{_check_gantry(gantry_id)}/claim/{_check_path(service)}/*"


def http_key(gantry_id: str | None, service: str) -> str:
    """Where `service` answers with its HTTP address (`shared.messages.ServiceEndpoint`):
    ``leafgrasp/<g>/<service>/http``, or ``leafgrasp/site/<service>/http`` for a site-wide one."""
    path = f"{_check_path(service)}/http"
    return site_key(path) if gantry_id is None else key_for(gantry_id, path)


def every_gantry(topic: str) -> str:
    """``leafgrasp/*/<topic>``: one per-gantry key on every gantry (for site-wide listeners)."""
    return f"{ROOT}/*/{_check_path(str(topic))}"


def parse_alive_key(key: str) -> tuple[str, str]:
    """``(gantry_id, service)`` of a liveliness key; ValueError for any other key."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[1], parts[3]


def has_wildcard(key: str) -> bool:
    return "*" in key or "$" in key
