"""The trainer's release sequence: strictly increasing, persisted before use, never reset by a restart."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.trainer.service import ReleaseSequence
from shared.errors import ModelError


def test_the_sequence_only_rises_and_survives_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "release_sequence.json"
    first = ReleaseSequence(path)
    a, b = first.next(), first.next()
    assert b > a >= 1
    assert json.loads(path.read_text()) == {"sequence": b}  # on disk before the release leaves
    again = ReleaseSequence(path)
    assert again.next() > b


def test_a_counter_ahead_of_the_clock_still_rises(tmp_path: Path) -> None:
    path = tmp_path / "release_sequence.json"
    path.write_text(json.dumps({"sequence": 10**15}))  # e.g. the clock went back since
    assert ReleaseSequence(path).next() == 10**15 + 1


def test_an_unreadable_counter_stops_the_trainer_rather_than_guessing(tmp_path: Path) -> None:
    path = tmp_path / "release_sequence.json"
    path.write_text("{not json")
    with pytest.raises(ModelError, match="refusing to guess"):
        ReleaseSequence(path)
