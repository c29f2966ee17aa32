"""The space around one plant where a grasp for it may lie: a vertical cylinder on its pot.

Motion refuses a plan whose grasp point (gantry frame) lies outside the target plant's
envelope: a point nearer a neighbour, under the soil or far above the canopy means the planner
saw something else (another plant, a bad depth map, a stale scene), and the gantry must not go
there. The defaults hold every leaf of the simulated levels (tips up to 0.34 m from the stem,
0.29 m above the soil over 320 generated plants) and stay under half the default bed's 0.75 m
plant spacing, so a point inside is nearer its own plant than any neighbour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.machine.bed import BedPlant

__all__ = ["PlantEnvelope"]


class PlantEnvelope(BaseModel):
    """A cylinder around the plant's pot centre (`BedPlant` x_m, y_m; z_m the soil surface)."""

    model_config = ConfigDict(frozen=True)

    xy_radius_m: float = Field(0.35, gt=0, description="horizontal distance from the pot centre")
    min_height_above_pot_m: float = Field(-0.02, description="lowest point, relative to the soil surface")
    max_height_above_pot_m: float = Field(0.5, gt=0, description="highest point, relative to the soil surface")

    @model_validator(mode="after")
    def _ordered(self) -> PlantEnvelope:
        if self.min_height_above_pot_m >= self.max_height_above_pot_m:
            raise ValueError("the envelope's lowest height must be below its highest")
        return self

    def violations(self, plant: BedPlant, point_gantry_m: Sequence[float]) -> list[str]:
        """Why `point_gantry_m` (x, y, z in metres, gantry frame) is outside; empty when inside."""
        x, y, z = (float(v) for v in point_gantry_m)
        problems: list[str] = []
        if not all(math.isfinite(v) for v in (x, y, z)):
            return [f"grasp point {x, y, z} is not finite"]
        dxy = math.hypot(x - plant.x_m, y - plant.y_m)
        if dxy > self.xy_radius_m:
            problems.append(
                f"{dxy * 1000:.0f} mm from plant {plant.plant_id}'s pot centre (at most {self.xy_radius_m * 1000:.0f} mm)"
            )
        height = z - plant.z_m
        if height < self.min_height_above_pot_m:
            problems.append(
                f"{height * 1000:.0f} mm above the pot's soil (at least {self.min_height_above_pot_m * 1000:.0f} mm)"
            )
        if height > self.max_height_above_pot_m:
            problems.append(
                f"{height * 1000:.0f} mm above the pot's soil (at most {self.max_height_above_pot_m * 1000:.0f} mm)"
            )
        return problems
