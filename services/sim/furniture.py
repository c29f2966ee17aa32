"""Scene furniture that is no plant: pots, seedling trays, bench edges and printed labels on stakes.

Everything here is real geometry in the plant's world frame (Z up, metres, the target pot's soil at
z = 0): boxes (`SolidBox`) the grasp physics can meet on the way down and the renderer ray-casts,
and vertical cylinders for the pots (`PotSpec`). The generators take the world's own RNG so a
scene stays one deterministic function of its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "SolidBox",
    "PotSpec",
    "LabelSpec",
    "POT_RIM_WIDTH_M",
    "seedling_tray",
    "bench",
    "label_stake",
    "label_texture",
]

# The pot's rim stands this far outside its soil radius (the renderer has always drawn it so).
POT_RIM_WIDTH_M = 0.008


@dataclass(frozen=True)
class SolidBox:
    """An axis-aligned box in world metres (z up, the pot's soil at z = 0)."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]
    kind: str  # "tray_rim" | "bench" | "label" | …


@dataclass(frozen=True)
class PotSpec:
    """A neighbour's pot: a vertical cylinder from the ground up to its soil (the rim outside it)."""

    centre_m: tuple[float, float, float]  # centre of its soil surface
    radius_m: float  # soil radius; the rim adds POT_RIM_WIDTH_M
    height_m: float  # soil surface above the ground it stands on
    plant: int  # index of the plant growing in it (0 is the target)


@dataclass(frozen=True)
class LabelSpec:
    """A printed plant label: the card `solids[card_index]` shows `text` and a QR-like code on top."""

    card_index: int  # index into PlantWorld.solids of the card (its stake is another "label" box)
    text: str
    code_seed: int  # seeds the QR-like block pattern
    paper_bgr: tuple[float, float, float]


def _avoid_pots(
    lo: float, hi: float, across: float, along_axis: int, pots: list[tuple[float, float, float]], margin_m: float
) -> list[tuple[float, float]]:
    """Split a wall's span [lo, hi] along `along_axis` where it would cross a pot (x, y, outer radius)."""
    spans = [(lo, hi)]
    for px, py, radius in pots:
        c_along, c_across = (px, py) if along_axis == 0 else (py, px)
        half = (radius + margin_m) ** 2 - (across - c_across) ** 2
        if half <= 0:
            continue
        cut_lo, cut_hi = c_along - np.sqrt(half), c_along + np.sqrt(half)
        kept = []
        for a, b in spans:
            if cut_hi <= a or cut_lo >= b:
                kept.append((a, b))
                continue
            if cut_lo > a:
                kept.append((a, float(cut_lo)))
            if cut_hi < b:
                kept.append((float(cut_hi), b))
        spans = kept
    return [(a, b) for a, b in spans if b - a > 0.004]


def seedling_tray(
    rng: np.random.Generator, ground_z_m: float, pots: list[tuple[float, float, float]]
) -> list[SolidBox]:
    """Seedling trays side by side on the ground around the pots: outer rims and cell walls.

    The cells' soil is the ground at `ground_z_m`; the thin cell walls stand 6–15 mm above it and
    each tray's rim 15–25 mm (as on 1020 trays with cell inserts). Walls stop short of every pot
    (x, y, outer radius), which stands in a gap between trays.
    """
    cell_m = float(rng.uniform(0.04, 0.06))
    tray_x_m, tray_y_m = 0.27, 0.54
    origin = rng.uniform(-0.2, 0.0, 2)
    wall_m = float(rng.uniform(0.0012, 0.0022))
    inner_up_m = float(rng.uniform(0.006, 0.015))
    rim_m = float(rng.uniform(0.004, 0.006))
    rim_up_m = float(rng.uniform(0.015, 0.025))
    extent_m = 0.55  # trays cover ±0.55 m around the pot: wider than any view here
    boxes: list[SolidBox] = []
    for axis, size in ((0, tray_x_m), (1, tray_y_m)):
        # Walls across `axis` (constant coordinate along it); the other axis spans the extent.
        other = 1 - axis
        start = origin[axis] - np.ceil((extent_m + origin[axis]) / size) * size
        coords: list[tuple[float, float, float]] = []  # (position, thickness, height above ground)
        pos = float(start)
        while pos < extent_m:
            coords.append((pos, rim_m, rim_up_m))
            n_cells = int(round(size / cell_m))
            for k in range(1, n_cells):
                coords.append((pos + k * size / n_cells, wall_m, inner_up_m))
            pos += size
        for at, thick, up in coords:
            if abs(at) > extent_m:
                continue
            for lo, hi in _avoid_pots(-extent_m, extent_m, at, other, pots, 0.005):
                mn = [0.0, 0.0, ground_z_m - 0.02]
                mx = [0.0, 0.0, ground_z_m + up]
                mn[axis], mx[axis] = at - thick / 2, at + thick / 2
                mn[other], mx[other] = lo, hi
                boxes.append(SolidBox((mn[0], mn[1], mn[2]), (mx[0], mx[1], mx[2]), "tray_rim"))
    return boxes


def bench(
    rng: np.random.Generator, ground_z_m: float, pots: list[tuple[float, float, float]]
) -> tuple[list[SolidBox], float]:
    """A greenhouse bench whose top is the ground, with its edge and raised lip in view.

    Returns the bench top and the lip (kind "bench") and the floor's height (0.7–0.8 m below the
    top), which the renderer uses as the ground beyond the edge. The edge runs along a world axis
    on one side, 3–25 cm beyond the outermost pot on that side, so every pot stands on the bench.
    """
    axis = int(rng.integers(2))
    sign = float(rng.choice([-1.0, 1.0]))
    reach = max(sign * (p[axis]) + p[2] for p in pots)
    edge = sign * (reach + float(rng.uniform(0.03, 0.25)))
    lip_m = float(rng.uniform(0.025, 0.04))
    lip_up_m = float(rng.uniform(0.01, 0.03))
    floor_z = ground_z_m - float(rng.uniform(0.7, 0.8))
    far = 3.0
    top_mn, top_mx = [-far, -far, floor_z], [far, far, ground_z_m]
    lip_mn, lip_mx = [-far, -far, floor_z], [far, far, ground_z_m + lip_up_m]
    if sign > 0:
        top_mx[axis] = edge - lip_m
        lip_mn[axis], lip_mx[axis] = edge - lip_m, edge
    else:
        top_mn[axis] = edge + lip_m
        lip_mn[axis], lip_mx[axis] = edge, edge + lip_m
    top = SolidBox((top_mn[0], top_mn[1], top_mn[2]), (top_mx[0], top_mx[1], top_mx[2]), "bench")
    lip = SolidBox((lip_mn[0], lip_mn[1], lip_mn[2]), (lip_mx[0], lip_mx[1], lip_mx[2]), "bench")
    return [top, lip], floor_z


def label_stake(
    rng: np.random.Generator, foot_m: tuple[float, float, float], card_index: int
) -> tuple[list[SolidBox], LabelSpec]:
    """A T-label: a stake from `foot_m` (in soil) up to a horizontal printed card 4–12 cm above it.

    The card is 45–70 × 18–28 mm and 1.5 mm thick; its top carries the plant's code in print and a
    QR-like block pattern. Returns [stake, card] (kind "label"); `card_index` is where the card will
    sit in the world's solids.
    """
    fx, fy, fz = foot_m
    height_m = float(rng.uniform(0.04, 0.12))
    long_m, short_m = float(rng.uniform(0.045, 0.07)), float(rng.uniform(0.018, 0.028))
    along_x = bool(rng.integers(2))
    hx, hy = (long_m / 2, short_m / 2) if along_x else (short_m / 2, long_m / 2)
    top = fz + height_m
    stake_half = 0.004
    stake = SolidBox((fx - stake_half, fy - 0.001, fz - 0.03), (fx + stake_half, fy + 0.001, top - 0.0015), "label")
    card = SolidBox((fx - hx, fy - hy, top - 0.0015), (fx + hx, fy + hy, top), "label")
    row = "ABCDEFGH"[int(rng.integers(8))]
    text = f"{row}{int(rng.integers(1, 13)):02d}-{int(rng.integers(100, 1000))}"
    paper = (235.0, 240.0, 240.0) if rng.random() < 0.6 else (90.0, 225.0, 240.0)  # white or yellow
    return [stake, card], LabelSpec(card_index, text, int(rng.integers(2**31)), paper)


def label_texture(label: LabelSpec, card: SolidBox, px_per_m: float = 8000.0) -> np.ndarray:
    """The card's printed top face as a BGR float32 image: rows along world y, columns along world x.

    Text by cv2.putText and a 21×21 QR-like pattern with its three finder squares, laid out along
    the card's long side whatever its orientation in the world.
    """
    w = max(8, int(round((card.max_m[0] - card.min_m[0]) * px_per_m)))
    h = max(8, int(round((card.max_m[1] - card.min_m[1]) * px_per_m)))
    along_x = w >= h
    cols, rows = (w, h) if along_x else (h, w)  # draw with the long side horizontal, then turn
    img = np.empty((rows, cols, 3), np.uint8)
    img[:] = np.asarray(label.paper_bgr, np.uint8)
    rng = np.random.default_rng(label.code_seed)
    code = rng.random((21, 21)) < 0.5
    for r0, c0 in ((0, 0), (0, 14), (14, 0)):
        code[r0:r0 + 7, c0:c0 + 7] = False
        code[r0:r0 + 7, c0] = code[r0:r0 + 7, c0 + 6] = True
        code[r0, c0:c0 + 7] = code[r0 + 6, c0:c0 + 7] = True
        code[r0 + 2:r0 + 5, c0 + 2:c0 + 5] = True
    side = int(rows * 0.8)
    qr = cv2.resize((~code).astype(np.uint8) * 255, (side, side), interpolation=cv2.INTER_NEAREST)
    top = (rows - side) // 2
    left = cols - side - top
    img[top:top + side, left:left + side] = qr[..., None]
    scale = rows / 60.0
    cv2.putText(img, label.text, (int(0.05 * cols), int(0.45 * rows)), cv2.FONT_HERSHEY_SIMPLEX, 0.75 * scale,
                (20, 20, 20), max(1, int(2 * scale)), cv2.LINE_AA)
    cv2.putText(img, "TOM", (int(0.05 * cols), int(0.85 * rows)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                (20, 20, 20), max(1, int(1.5 * scale)), cv2.LINE_AA)
    if not along_x:
        img = np.ascontiguousarray(np.rot90(img))
    return img.astype(np.float32)
