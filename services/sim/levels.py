"""The scene generator's difficulty level names (no heavy imports: the CLI lists them at start-up)."""

from __future__ import annotations

__all__ = ["DIFFICULTIES", "WIDE_DIFFICULTIES", "ALL_DIFFICULTIES"]

DIFFICULTIES = ("easy", "medium", "hard")  # the mixed scene sets cycle through these
# "dense": a crowded canopy beyond "hard" (more, closer leaves, more compound leaves and neighbours,
# harsher light and camera tilt), generated only when asked for by name, so the seeds of the mixed
# sets keep their scenes.
# The wider world (issue 10): levels of their own code path and RNG stream, so the four above keep
# every seed's scene byte for byte. Each level's nuisances and ranges are in `plant._WIDE_LEVELS`
# and the README's table.
WIDE_DIFFICULTIES = ("compound", "crowded", "tilted", "tilted_nopose", "wild")
ALL_DIFFICULTIES = (*DIFFICULTIES, "dense", *WIDE_DIFFICULTIES)
