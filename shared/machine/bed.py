"""The bed layout: where every plant the gantry can sample stands, in the gantry frame.

`Bed` is the JSON of motion's ``GET /v1/bed`` and of the bed file both motion and the sim read
(``LEAFGRASP_MOTION_BED_FILE`` / ``LEAFGRASP_SIM_BED_FILE``), so both sides agree on every plant's
position; `grid_bed` is the default layout of both.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.errors import BadInput

__all__ = ["BedPlant", "Bed", "grid_bed", "load_bed"]


class BedPlant(BaseModel):
    """One plant on the bed: gantry-frame position of its pot's soil-surface centre (metres)."""

    model_config = ConfigDict(frozen=True)

    plant_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")
    x_m: float
    y_m: float
    z_m: float = Field(0.0, description="height of the pot's soil surface in the gantry frame")


class Bed(BaseModel):
    """``GET /v1/bed``: every plant the gantry can sample."""

    plants: list[BedPlant]

    @model_validator(mode="after")
    def _unique(self) -> Bed:
        ids = [p.plant_id for p in self.plants]
        if len(set(ids)) != len(ids):
            raise ValueError("plant ids on a bed must be unique")
        return self

    def by_id(self) -> dict[str, BedPlant]:
        return {p.plant_id: p for p in self.plants}


def grid_bed(
    *,
    rows: int = 2,
    cols: int = 4,
    length_m: float = 3.0,
    width_m: float = 1.5,
    soil_z_m: float = 0.0,
) -> Bed:
    """Plants on a regular grid: row letters A, B, … across the bed (Y), numbers 01… along it (X),
    each at the centre of its cell."""
    if not (1 <= rows <= 26 and 1 <= cols <= 99):
        raise BadInput("a grid bed has 1..26 rows and 1..99 columns")
    plants = [
        BedPlant(
            plant_id=f"{chr(ord('A') + r)}{c + 1:02d}",
            x_m=round((c + 0.5) * length_m / cols, 6),
            y_m=round((r + 0.5) * width_m / rows, 6),
            z_m=soil_z_m,
        )
        for r in range(rows)
        for c in range(cols)
    ]
    return Bed(plants=plants)


def load_bed(path: Path) -> Bed:
    """The bed of a JSON file (as ``GET /v1/bed`` returns it); BadInput naming the file otherwise."""
    try:
        return Bed.model_validate_json(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise BadInput(f"bed file {path}: {exc}") from exc
