"""Geometry of bounded streaming to grbl: split a move into segments, and measure how much travel
the controller still has queued from the position it reports.

Why: grbl has no host watchdog. A line it has accepted runs to its end even when the host that
sent it is dead, so the travel a dead host can leave behind is whatever it had queued. The driver
keeps that below a bound by sending long moves as segments and sending the next one only when
the reported position shows the earlier ones nearly done. Lengths are Euclidean over all axes in
the controller's own units (mm, and degrees for rotary axes), the same measure grbl uses for
the feed rate, so a bound on it bounds the linear travel too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from shared.protocols import grbl

__all__ = ["Segment", "split_move", "queued_travel", "ON_PATH_TOLERANCE_MM"]

# A reported position within this of a segment lies on it: reports have 3 decimals and targets
# are rounded to 3 decimals; a stepper is quantised to 1/steps-per-mm (0.0125 mm at 80 steps/mm).
ON_PATH_TOLERANCE_MM = 0.05


@dataclass(eq=False)
class Segment:
    """One line of a streamed move, from `start` to `end` (full axis vectors)."""

    line: str
    command_id: str
    start: tuple[float, ...]
    end: tuple[float, ...]
    length_mm: float
    entry: Any = None  # the driver's pending entry once sent


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


def _distance_to_segment(p: Sequence[float], seg: Segment) -> float:
    if seg.length_mm <= 0:
        return _distance(p, seg.end)
    d = [e - s for s, e in zip(seg.start, seg.end, strict=True)]
    t = sum((pi - si) * di for pi, si, di in zip(p, seg.start, d, strict=True)) / (seg.length_mm**2)
    t = min(1.0, max(0.0, t))
    return _distance(p, [s + t * di for s, di in zip(seg.start, d, strict=True)])


def split_move(
    start: Sequence[float],
    target: Mapping[str, float],
    *,
    axes: str,
    max_segment_mm: float,
    line_for: Any,
    final_line: str,
    command_id: str,
) -> list[Segment]:
    """The move from `start` to `target` (some axes by letter) as segments of at most
    `max_segment_mm`; the last one is `final_line` (the move's own line, exactly), the others
    name only the axes that move. `line_for(words)` builds a line from axis words."""
    end = tuple(float(target.get(a, s)) for a, s in zip(axes, start, strict=True))
    length = _distance(start, end)
    count = max(1, math.ceil(length / max_segment_mm - 1e-9))
    segments: list[Segment] = []
    prev = tuple(float(v) for v in start)
    moving = [a for a, s, e in zip(axes, start, end, strict=True) if abs(e - s) > 0]
    for k in range(1, count + 1):
        if k == count:
            point, line, cid = end, final_line, command_id if count == 1 else f"{command_id}.{k}"
        else:
            # Rounded as the line carries them, so the tracked path is the one grbl plans.
            point = tuple(round(s + (e - s) * k / count, 3) for s, e in zip(start, end, strict=True))
            words = {a: point[axes.index(a)] for a in moving}
            line, cid = line_for(grbl.format_axis_words(words)), command_id if k == 1 else f"{command_id}.{k}"
        segments.append(Segment(line, cid, prev, point, _distance(prev, point)))
        prev = point
    return segments


def queued_travel(segments: Sequence[Segment], position: Sequence[float]) -> tuple[int, float]:
    """(how many of `segments`, in execution order, are behind `position`; the travel still
    ahead of it to the end of the last). The machine is on the first segment it lies on: where
    a path comes back over itself that is the earlier one, which overstates what is queued —
    the safe side. A position on none of them (a report older than the path) counts it all."""
    segments = list(segments)
    on: int | None = None
    for i, seg in enumerate(segments):
        if _distance_to_segment(position, seg) <= ON_PATH_TOLERANCE_MM:
            on = i
            break
    if on is None:
        return 0, sum(s.length_mm for s in segments)
    ahead = _distance(position, segments[on].end) + sum(s.length_mm for s in segments[on + 1 :])
    return on, ahead
