"""Procedural potted plants: leaf, leaflet, stem and petiole geometry sampled as dense surface points.

A plant lives in its own world frame: Z up, origin at the centre of the pot's soil surface,
metres. Every leaf is a parametric surface (midrib coordinate x, lateral coordinate y, height
z = droop + cupping) sampled on a regular grid whose spacing is finer than the camera's pixel
footprint, so point splatting renders it without holes. The same grid is the leaf's own raster
for ground truth (distance to its true outline in millimetres, including parts hidden by
other leaves).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from services.sim.furniture import (
    POT_RIM_WIDTH_M,
    LabelSpec,
    PotSpec,
    SolidBox,
    bench,
    label_stake,
    seedling_tray,
)
from services.sim.levels import ALL_DIFFICULTIES, DIFFICULTIES, WIDE_DIFFICULTIES

__all__ = [
    "LeafSpec",
    "TubeSpec",
    "PlantWorld",
    "SolidBox",
    "PotSpec",
    "LabelSpec",
    "SurfacePoints",
    "DIFFICULTIES",
    "WIDE_DIFFICULTIES",
    "ALL_DIFFICULTIES",
    "generate_world",
    "sample_leaf",
    "sample_tube",
    "leaf_half_width_m",
    "leaf_local_m",
]


# Point kinds in SurfacePoints.kind
KIND_LEAF = 1
KIND_STEM = 2


@dataclass(frozen=True)
class LeafSpec:
    """One simple leaf or one leaflet of a compound leaf."""

    instance_id: int
    base_m: tuple[float, float, float]
    azimuth_rad: float  # direction of the midrib in the XY plane
    elevation_rad: float  # midrib angle above horizontal at the base
    roll_rad: float  # twist about the midrib
    length_m: float
    half_width_m: float
    shape: str  # "ovate" | "elliptic" | "lanceolate"
    droop_per_m: float  # z -= droop * x^2 (tip bends down)
    cup_per_m: float  # z += cup * y^2 (edges up when > 0)
    teeth: int  # serration teeth along one side (0: entire margin)
    serration: float  # relative depth of the teeth
    colour_bgr: tuple[float, float, float]
    texture_seed: int
    compound_parent: int | None = None  # id of the compound leaf this leaflet belongs to
    plant: int = 0  # which plant of the scene it grows on: 0 the target, 1… its neighbours


@dataclass(frozen=True)
class TubeSpec:
    """A stem, petiole or rachis: a tube along a quadratic Bezier curve."""

    start_m: tuple[float, float, float]
    control_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float
    colour_bgr: tuple[float, float, float]
    plant: int = 0  # which plant it belongs to (0 the target)


@dataclass
class PlantWorld:
    """Everything the renderer and the grasp judge need to know about one plant."""

    seed: int
    difficulty: str
    leaves: list[LeafSpec]
    tubes: list[TubeSpec]
    pot_radius_m: float
    pot_height_m: float
    soil_colour_bgr: tuple[float, float, float]
    background: str  # "tray" | "soil"
    light_dir: tuple[float, float, float]  # unit vector towards the light
    gain: float
    colour_temperature_bgr: tuple[float, float, float]
    shadow_strength: float
    noise_sigma: float
    camera_height_m: float
    camera_tilt_deg: tuple[float, float]  # about camera x, about camera y
    camera_offset_m: tuple[float, float]
    extra: dict[str, float] = field(default_factory=dict)
    # Solid things of the scene that are no plant (tray walls, bench edges, label stakes): what the
    # descending fingers can hit besides leaves, stems and the pot (whose rim follows from the pot).
    solids: list[SolidBox] = field(default_factory=list)
    # The wider levels' world (defaults: what the four original levels have always had).
    pots: list[PotSpec] = field(default_factory=list)  # neighbour plants' pots (the target's is above)
    labels: list[LabelSpec] = field(default_factory=list)  # printed cards among the solids
    pose_reported: bool = True  # False: the camera's pose is not reported with the pair
    floor_z_m: float | None = None  # ground beyond a bench's edge; None: the ground is at -pot_height_m
    blur_sigma_px: float = 0.6  # lens blur (Gaussian sigma, pixels)
    specular_strength: float = 0.0  # peak of the leaves' Blinn-Phong highlight, share of full scale
    specular_exponent: float = 30.0
    leaf_shadow_strength: float = 0.0  # darkening of leaves in other leaves' shadow (0: none cast)


@dataclass
class SurfacePoints:
    """Dense surface samples of a world (all float32 unless noted)."""

    xyz: np.ndarray  # (N, 3) world metres
    normal: np.ndarray  # (N, 3) world unit normals
    colour: np.ndarray  # (N, 3) BGR albedo 0..255
    instance: np.ndarray  # (N,) int32 leaf instance id, 0 for tubes
    kind: np.ndarray  # (N,) uint8 KIND_LEAF / KIND_STEM
    edge_mm: np.ndarray  # (N,) distance to the leaf's true outline, mm (0 for tubes)
    midrib_mm: np.ndarray  # (N,) distance across the leaf to its midrib, mm (0 for tubes)


def _half_width_profile(shape: str, s: np.ndarray) -> np.ndarray:
    """Half-width along the midrib, 0..1, for normalised midrib position s in [0, 1]."""
    if shape == "ovate":  # widest nearer the base
        prof = np.power(s, 0.55) * np.power(1.0 - s, 0.95)
    elif shape == "lanceolate":
        prof = np.power(s, 0.45) * np.power(1.0 - s, 1.3)
    else:  # elliptic
        prof = np.power(s * (1.0 - s), 0.62)
    return prof / max(float(prof.max()), 1e-9)


def _leaf_texture(spec: LeafSpec, size: tuple[int, int]) -> np.ndarray:
    """A leaf-space albedo texture (rows across the leaf, cols along it), BGR float32.

    Built one colour plane at a time (the same float32 sums per element as on the BGR image, without
    numpy's slow broadcasts over a last axis of three) and interleaved at the end."""
    rng = np.random.default_rng(spec.texture_seed)
    h, w = size
    planes = [np.full((h, w), c, np.float32) for c in spec.colour_bgr]
    # Mottling at several scales: the fine scale gives stereo matching its texture.
    for cells, amp in ((6, 16.0), (24, 10.0), (96, 9.0), (320, 7.0)):
        noise = rng.standard_normal((max(2, cells * h // w), cells)).astype(np.float32)
        layer = amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
        for plane in planes:
            plane += layer
    ys = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
    xs = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
    midrib = np.exp(-((ys / 0.035) ** 2)) * (1.0 - 0.6 * xs)
    # Lateral veins run from the midrib towards the margin and the tip.
    phase = (xs - 0.9 * np.abs(ys)) * 9.0
    veins = np.exp(-((phase - np.round(phase)) ** 2) / 0.004) * (np.abs(ys) < 0.9)
    light = 45.0 * midrib + 18.0 * veins
    planes[0] += 0.4 * light
    planes[1] += light
    planes[2] += 0.7 * light
    for plane in planes:
        np.clip(plane, 0.0, 255.0, out=plane)
    return cv2.merge(planes)


def _rotation(azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """Leaf frame → world: roll about the midrib, raise by elevation, turn by azimuth."""
    cr, sr = np.cos(roll), np.sin(roll)
    ce, se = np.cos(elevation), np.sin(elevation)
    ca, sa = np.cos(azimuth), np.sin(azimuth)
    r_roll = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    r_elev = np.array([[ce, 0, -se], [0, 1, 0], [se, 0, ce]])
    r_az = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    return (r_az @ r_elev @ r_roll).astype(np.float32)


def _distance_to_outline_px(inside: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance of each inside pixel to the nearest outside pixel, in pixels.

    OpenCV's precise distance transform is this exact distance, but its float32 result is not
    bit-reproducible: the last bit differs from call to call on the same raster (measured:
    alternate calls disagree, whatever the thread count). The squared distance is a whole
    number of pixels², so rounding it recovers the exact value and a scene is the same for a
    seed in every process and run.
    """
    dist = cv2.distanceTransform(np.pad(inside.astype(np.uint8), 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    return np.sqrt(np.rint(dist.astype(np.float64) ** 2)).astype(np.float32)


def leaf_half_width_m(spec: LeafSpec, x_m: np.ndarray) -> np.ndarray:
    """The leaf's true outline: half-width (m) at midrib positions `x_m` (m from the base), teeth included."""
    s = x_m / spec.length_m
    width = spec.half_width_m * _half_width_profile(spec.shape, s)
    if spec.teeth > 0:
        saw = (s * spec.teeth) % 1.0
        # Teeth point towards the tip and fade out at base and tip.
        width = width * (1.0 + spec.serration * (saw - 0.5) * np.sqrt(np.clip(np.sin(np.pi * s), 0.0, 1.0)))
    return width


def leaf_local_m(spec: LeafSpec, xyz_world_m: np.ndarray) -> np.ndarray:
    """World points in the leaf's own frame (x along the midrib, y across, z off the flat blade), metres."""
    rot = _rotation(spec.azimuth_rad, spec.elevation_rad, spec.roll_rad).astype(np.float64)
    return np.asarray((np.asarray(xyz_world_m, np.float64) - np.asarray(spec.base_m)) @ rot)


def sample_leaf(spec: LeafSpec, spacing_m: float, *, colour: bool = True) -> SurfacePoints:
    """Sample one leaf's surface on a grid of `spacing_m` in leaf space. `colour=False` leaves the
    albedo black: the grasp physics needs the geometry only, and the texture is most of the cost
    (11 ms of 15 ms per leaf here)."""
    n_x = max(8, int(np.ceil(spec.length_m / spacing_m)) + 1)
    n_y = max(8, int(np.ceil(2.0 * spec.half_width_m * (1.0 + spec.serration) / spacing_m)) + 1)
    x = np.linspace(0.0, spec.length_m, n_x, dtype=np.float32)
    half_span = spec.half_width_m * (1.0 + spec.serration)
    y = np.linspace(-half_span, half_span, n_y, dtype=np.float32)
    width = leaf_half_width_m(spec, x)
    inside = np.abs(y)[:, None] <= width[None, :]  # (n_y, n_x) leaf-space raster
    edge_px = _distance_to_outline_px(inside)
    iy, ix = np.nonzero(inside)
    lx, ly = x[ix], y[iy]
    lz = -spec.droop_per_m * lx * lx + spec.cup_per_m * ly * ly
    dzdx = -2.0 * spec.droop_per_m * lx
    dzdy = 2.0 * spec.cup_per_m * ly
    local = np.stack([lx, ly, lz], axis=1)
    # The unit normal of (-dzdx, -dzdy, 1): the same float32 sum of squares as np.linalg.norm's
    # (in order) and the same quotients, without its passes over an (N, 3) array.
    norm = np.sqrt(dzdx * dzdx + dzdy * dzdy + np.float32(1.0))
    nloc = np.stack([-dzdx / norm, -dzdy / norm, np.float32(1.0) / norm], axis=1)
    rot = _rotation(spec.azimuth_rad, spec.elevation_rad, spec.roll_rad)
    xyz = local @ rot.T + np.asarray(spec.base_m, np.float32)
    normal = nloc @ rot.T
    count = len(ix)
    if colour:
        tex = _leaf_texture(spec, (256, 512))
        tu = np.clip((lx / spec.length_m) * 511.0, 0, 511).astype(np.int32)
        tv = np.clip((ly / half_span * 0.5 + 0.5) * 255.0, 0, 255).astype(np.int32)
        albedo = np.take(tex.reshape(-1, 3), tv * 512 + tu, axis=0)  # tex[tv, tu], as one gather
    else:
        albedo = np.zeros((count, 3), np.float32)
    return SurfacePoints(
        xyz=xyz.astype(np.float32, copy=False),
        normal=normal.astype(np.float32, copy=False),
        colour=albedo.astype(np.float32, copy=False),
        instance=np.full(count, spec.instance_id, np.int32),
        kind=np.full(count, KIND_LEAF, np.uint8),
        edge_mm=(edge_px[inside] * spacing_m * 1000.0).astype(np.float32, copy=False),  # edge_px[iy, ix]
        midrib_mm=(np.abs(ly) * 1000.0).astype(np.float32, copy=False),
    )


def sample_tube(spec: TubeSpec, spacing_m: float, seed: int) -> SurfacePoints:
    """Sample a tube's surface; only what a camera above can see matters, but sample it all."""
    p0, p1, p2 = (np.asarray(p, np.float32) for p in (spec.start_m, spec.control_m, spec.end_m))
    approx_len = float(np.linalg.norm(p1 - p0) + np.linalg.norm(p2 - p1))
    n_t = max(4, int(np.ceil(approx_len / spacing_m)))
    n_a = max(8, int(np.ceil(2 * np.pi * spec.radius_m / spacing_m)))
    t = np.linspace(0.0, 1.0, n_t, dtype=np.float32)[:, None]
    centre = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
    tangent = 2 * (1 - t) * (p1 - p0) + 2 * t * (p2 - p1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    helper = np.where(np.abs(tangent[:, 2:3]) < 0.9, [[0, 0, 1]], [[1, 0, 0]]).astype(np.float32)
    side = np.cross(tangent, helper)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    up = np.cross(tangent, side)
    ang = np.linspace(0, 2 * np.pi, n_a, endpoint=False, dtype=np.float32)
    ca, sa = np.cos(ang)[None, :], np.sin(ang)[None, :]
    # Ring k of the tube at angle a: cos a · side + sin a · up, one coordinate at a time ((n_t, n_a)
    # each: the same float32 products and sums as broadcasting over a last axis of three, faster).
    ring = [ca * side[:, k:k + 1] + sa * up[:, k:k + 1] for k in range(3)]
    normal = cv2.merge(ring).reshape(-1, 3)
    xyz = cv2.merge([centre[:, k:k + 1] + spec.radius_m * ring[k] for k in range(3)]).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    colour = np.asarray(spec.colour_bgr, np.float32)[None, :] + rng.normal(0, 8.0, (len(xyz), 1)).astype(
        np.float32
    )
    count = len(xyz)
    return SurfacePoints(
        xyz=xyz.astype(np.float32),
        normal=normal.astype(np.float32),
        colour=np.clip(colour, 0, 255).astype(np.float32),
        instance=np.zeros(count, np.int32),
        kind=np.full(count, KIND_STEM, np.uint8),
        edge_mm=np.zeros(count, np.float32),
        midrib_mm=np.zeros(count, np.float32),
    )


_LEAF_GREENS_BGR = ((48, 128, 62), (40, 112, 58), (55, 140, 88), (36, 120, 75), (60, 150, 96), (45, 100, 50))


def _leaf_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    base = np.asarray(_LEAF_GREENS_BGR[rng.integers(len(_LEAF_GREENS_BGR))], np.float64)
    base = base * rng.uniform(0.85, 1.15) + rng.normal(0, 5, 3)
    return (float(base[0]), float(base[1]), float(base[2]))


def _simple_leaf(
    rng: np.random.Generator, instance_id: int, base: np.ndarray, azimuth: float, scale: float, **over: object
) -> LeafSpec:
    shape = str(rng.choice(["ovate", "elliptic", "lanceolate"], p=[0.5, 0.35, 0.15]))
    length = float(rng.uniform(0.065, 0.12) * scale)
    ratio = {"ovate": (0.28, 0.4), "elliptic": (0.22, 0.32), "lanceolate": (0.15, 0.22)}[shape]
    params: dict[str, object] = dict(
        instance_id=instance_id,
        base_m=(float(base[0]), float(base[1]), float(base[2])),
        azimuth_rad=float(azimuth),
        elevation_rad=float(rng.uniform(0.05, 0.45)),
        roll_rad=float(rng.normal(0, 0.12)),
        length_m=length,
        half_width_m=float(length * rng.uniform(*ratio)),
        shape=shape,
        droop_per_m=float(rng.uniform(1.0, 6.0)),
        cup_per_m=float(rng.uniform(-6.0, 10.0)),
        teeth=int(rng.choice([0, 0, 9, 14, 20])),
        serration=float(rng.uniform(0.04, 0.1)),
        colour_bgr=_leaf_colour(rng),
        texture_seed=int(rng.integers(2**31)),
    )
    params.update(over)
    return LeafSpec(**params)  # type: ignore[arg-type]


def _compound_leaf(
    rng: np.random.Generator, first_id: int, base: np.ndarray, azimuth: float, parent_id: int
) -> tuple[list[LeafSpec], list[TubeSpec]]:
    """A tomato-like pinnate leaf: a rachis with a terminal leaflet and 1–2 lateral pairs, each leaflet on a petiolule."""
    rachis_len = float(rng.uniform(0.12, 0.2))
    elev = float(rng.uniform(0.1, 0.35))
    direction = np.array([np.cos(azimuth) * np.cos(elev), np.sin(azimuth) * np.cos(elev), np.sin(elev)])
    tip = base + direction * rachis_len - np.array([0, 0, rng.uniform(0.0, 0.02)])
    ctrl = base + direction * rachis_len * 0.5 + np.array([0, 0, 0.01])
    colour = (60.0, 135.0, 105.0)
    rachis = TubeSpec(tuple(base), tuple(ctrl), tuple(tip), float(rng.uniform(0.0015, 0.0025)), colour)  # type: ignore[arg-type]
    leaflets: list[LeafSpec] = []
    tubes = [rachis]
    next_id = first_id
    leaf_colour = np.asarray(_leaf_colour(rng))
    teeth, serration = int(rng.choice([10, 16, 22])), float(rng.uniform(0.06, 0.12))

    def leaflet(at: np.ndarray, ang: float, scale: float) -> None:
        # Each leaflet sits on a short petiolule, as on a tomato leaf, so neighbours rarely overlap.
        nonlocal next_id
        stalk = float(rng.uniform(0.008, 0.015))
        base = at + np.array([np.cos(ang), np.sin(ang), 0.0]) * stalk + np.array([0, 0, 0.002])
        tubes.append(TubeSpec(tuple(at), tuple((at + base) / 2), tuple(base), 0.0012, colour))  # type: ignore[arg-type]
        tint = leaf_colour * rng.uniform(0.94, 1.06, 3)
        leaflets.append(_simple_leaf(rng, next_id, base, ang, scale, teeth=teeth, serration=serration,
                                     colour_bgr=(float(tint[0]), float(tint[1]), float(tint[2])),
                                     compound_parent=parent_id, shape="ovate"))
        next_id += 1

    leaflet(tip, azimuth, 0.7)  # terminal leaflet
    pairs = int(rng.integers(1, 3))
    for k in range(pairs):
        t = 0.3 + 0.5 * (k / max(pairs - 1, 1)) if pairs > 1 else 0.5
        at = (1 - t) ** 2 * base + 2 * (1 - t) * t * ctrl + t**2 * tip
        for sign in (-1.0, 1.0):
            leaflet(at, azimuth + sign * float(rng.uniform(1.0, 1.4)), 0.55)
    return leaflets, tubes


def _top_m(leaves: list[LeafSpec]) -> float:
    """Highest point any leaf can reach (its base plus its rise at the base angle)."""
    return max(leaf.base_m[2] + leaf.length_m * max(np.sin(leaf.elevation_rad), 0.0) for leaf in leaves)


def _soil_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Potting-soil browns: red above green above blue."""
    red = float(rng.uniform(75, 115))
    return (red * float(rng.uniform(0.42, 0.58)), red * float(rng.uniform(0.66, 0.78)), red)


def generate_world(seed: int, difficulty: str = "medium") -> PlantWorld:
    """A deterministic plant for `seed`; difficulty sets leaf count, overlap and nuisance levels."""
    if difficulty not in ALL_DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {ALL_DIFFICULTIES}, not {difficulty!r}")
    if difficulty in WIDE_DIFFICULTIES:
        return _wide_world(seed, difficulty)
    rng = np.random.default_rng(seed)
    level = ALL_DIFFICULTIES.index(difficulty)
    n_simple = int(rng.integers(*((3, 6), (5, 9), (7, 12), (10, 16))[level]))
    n_compound = int(rng.integers(*((0, 1), (0, 2), (1, 3), (2, 4))[level]))
    n_neighbour = int(rng.integers(*((0, 1), (0, 2), (1, 4), (2, 5))[level]))
    pot_radius = float(rng.uniform(0.06, 0.09))
    pot_height = float(rng.uniform(0.1, 0.14))
    stem_top = float(rng.uniform(0.1, 0.22))
    stem_colour = (70.0, 140.0, 120.0)
    tubes = [TubeSpec((0.0, 0.0, 0.0), (0.005, -0.004, stem_top / 2), (0.0, 0.0, stem_top),
                      float(rng.uniform(0.003, 0.005)), stem_colour)]
    leaves: list[LeafSpec] = []
    next_id = 1
    # Leaves attach along the stem at spread-out azimuths (phyllotaxis-like golden angle).
    az0 = float(rng.uniform(0, 2 * np.pi))
    spread = (1.0, 0.75, 0.55, 0.45)[level]  # denser canopies attach leaves closer to the stem
    n_attach = n_simple + n_compound
    compound_slots = set(rng.choice(n_attach, size=n_compound, replace=False).tolist()) if n_compound else set()
    for k in range(n_attach):
        azimuth = az0 + k * 2.39996 + float(rng.normal(0, 0.25))
        height = stem_top * (0.35 + 0.65 * (k + 1) / n_attach) + float(rng.normal(0, 0.01))
        attach = np.array([0.0, 0.0, height])
        petiole_len = float(rng.uniform(0.02, 0.06) * spread + 0.01)
        base = attach + np.array([np.cos(azimuth), np.sin(azimuth), 0.0]) * petiole_len + np.array(
            [0, 0, rng.uniform(-0.005, 0.015)]
        )
        if k in compound_slots:
            parent = 1000 + k
            leaflets, compound_tubes = _compound_leaf(rng, next_id, base, azimuth, parent)
            leaves.extend(leaflets)
            tubes.extend(compound_tubes)
            next_id += len(leaflets)
        else:
            leaves.append(_simple_leaf(rng, next_id, base, azimuth, 1.0))
            next_id += 1
        ctrl = (attach + base) / 2 + np.array([0, 0, 0.01])
        tubes.append(TubeSpec(tuple(attach), tuple(ctrl), tuple(base), float(rng.uniform(0.0015, 0.0028)), stem_colour))  # type: ignore[arg-type]
    for _ in range(n_neighbour):
        # A neighbouring plant's leaf reaching in from outside the view, pointing inwards.
        ang = float(rng.uniform(0, 2 * np.pi))
        dist = float(rng.uniform(0.2, 0.28))
        base = np.array([np.cos(ang) * dist, np.sin(ang) * dist, float(rng.uniform(0.02, 0.15))])
        leaves.append(_simple_leaf(rng, next_id, base, ang + np.pi + float(rng.normal(0, 0.3)), 1.1))
        next_id += 1
    light = np.array([rng.normal(0, 0.4), rng.normal(0, 0.4), 1.0])
    light /= np.linalg.norm(light)
    warm = float(rng.uniform(-1, 1)) * (0.06 + 0.05 * level)
    return PlantWorld(
        seed=seed,
        difficulty=difficulty,
        leaves=leaves,
        tubes=tubes,
        pot_radius_m=pot_radius,
        pot_height_m=pot_height,
        soil_colour_bgr=_soil_colour(rng),
        background=str(rng.choice(["tray", "soil"])),
        light_dir=(float(light[0]), float(light[1]), float(light[2])),
        gain=float(rng.uniform(*((0.9, 1.1), (0.8, 1.2), (0.65, 1.3), (0.6, 1.35))[level])),
        colour_temperature_bgr=(1.0 - warm, 1.0, 1.0 + warm),
        shadow_strength=float(rng.uniform(0.2, 0.35 + 0.15 * level)),
        noise_sigma=float(rng.uniform(1.0, 2.0 + 1.0 * level)),
        # The gantry images a plant from a height that keeps its tallest leaf in the working range.
        camera_height_m=max(float(rng.uniform(0.45, 0.55)), _top_m(leaves) + 0.3),
        camera_tilt_deg=(float(rng.normal(0, 1.0 + 1.5 * level)), float(rng.normal(0, 1.0 + 1.5 * level))),
        camera_offset_m=(float(rng.normal(0, 0.01)), float(rng.normal(0, 0.01))),
    )


def sample_world(world: PlantWorld, spacing_m: float) -> SurfacePoints:
    """All surface points of a world's plant (leaves and tubes), concatenated."""
    parts = [sample_leaf(leaf, spacing_m) for leaf in world.leaves]
    parts += [sample_tube(t, spacing_m, world.seed + i) for i, t in enumerate(world.tubes)]
    return SurfacePoints(
        xyz=np.concatenate([p.xyz for p in parts]),
        normal=np.concatenate([p.normal for p in parts]),
        colour=np.concatenate([p.colour for p in parts]),
        instance=np.concatenate([p.instance for p in parts]),
        kind=np.concatenate([p.kind for p in parts]),
        edge_mm=np.concatenate([p.edge_mm for p in parts]),
        midrib_mm=np.concatenate([p.midrib_mm for p in parts]),
    )


# ---- the wider world (issue 10) -------------------------------------------------------------


@dataclass(frozen=True)
class _WideLevel:
    """What one wider level draws: counts are half-open integer ranges, the rest uniform ranges."""

    simple_leaves: tuple[int, int]  # the target plant's simple leaves
    tomato_leaves: tuple[int, int]  # its compound (tomato-like) leaves
    neighbour_plants: tuple[int, int]  # whole plants in their own pots around it
    overhangs: tuple[int, int]  # neighbour leaves placed 5–15 cm above one of the target's leaves
    range_m: tuple[float, float]  # camera height above the highest leaf near the target
    tilt_deg: tuple[float, float]  # optical axis from the vertical
    pose_reported: float  # probability that the pose comes with the pair
    backgrounds: tuple[str, ...]
    labels: tuple[int, int]  # printed labels on stakes
    cup_per_m: tuple[float, float]  # curl (edges up when > 0)
    droop_per_m: tuple[float, float]
    specular: tuple[float, float]
    leaf_shadow: tuple[float, float]
    blur_sigma_px: tuple[float, float]
    noise_sigma: tuple[float, float]


_ALL_BACKGROUNDS = ("soil", "seedling_tray", "wood", "bench")
_WIDE_LEVELS = {
    # A tomato plant seen from close: compound leaves with small serrated leaflets, on trays or wood.
    "compound": _WideLevel((0, 3), (3, 7), (0, 1), (0, 1), (0.25, 0.35), (0.0, 2.0), 1.0,
                           ("seedling_tray", "wood", "soil"), (0, 2), (-8.0, 25.0), (2.0, 10.0),
                           (0.0, 0.25), (0.2, 0.45), (0.6, 1.2), (1.0, 3.0)),
    # Several potted plants per view, neighbours' leaves overhanging the target's from above.
    "crowded": _WideLevel((5, 10), (0, 3), (2, 5), (1, 3), (0.3, 0.5), (0.0, 2.0), 1.0,
                          ("bench", "seedling_tray", "soil", "wood"), (0, 3), (-6.0, 15.0), (1.0, 8.0),
                          (0.0, 0.3), (0.25, 0.5), (0.6, 1.2), (1.0, 3.5)),
    # A camera mounted 3–10° off the vertical, its pose reported with the pair …
    "tilted": _WideLevel((5, 9), (0, 2), (0, 2), (0, 1), (0.25, 0.5), (3.0, 10.0), 1.0,
                         _ALL_BACKGROUNDS, (0, 2), (-6.0, 15.0), (1.0, 8.0),
                         (0.0, 0.3), (0.2, 0.45), (0.6, 1.2), (1.0, 3.0)),
    # … or not (GeneratedScene.camera_pose is None).
    "tilted_nopose": _WideLevel((5, 9), (0, 2), (0, 2), (0, 1), (0.25, 0.5), (3.0, 10.0), 0.0,
                                _ALL_BACKGROUNDS, (0, 2), (-6.0, 15.0), (1.0, 8.0),
                                (0.0, 0.3), (0.2, 0.45), (0.6, 1.2), (1.0, 3.0)),
    # Every nuisance at once, each at its widest.
    "wild": _WideLevel((3, 12), (0, 4), (0, 4), (0, 3), (0.25, 0.5), (0.0, 10.0), 0.5,
                       _ALL_BACKGROUNDS, (0, 3), (-10.0, 35.0), (1.0, 14.0),
                       (0.0, 0.6), (0.0, 0.6), (0.6, 2.0), (1.0, 6.0)),
}
# Each level draws from its own stream, so no level's seed shares draws with another's.
_WIDE_STREAM = {name: 0x77_1D_00 + i for i, name in enumerate(WIDE_DIFFICULTIES)}

# Leaf colours from yellow-green to dark green, and purple-tinged (anthocyanin) greens.
_PALETTES_BGR: dict[str, tuple[tuple[float, float, float], ...]] = {
    "yellow_green": ((42.0, 168.0, 150.0), (50.0, 178.0, 140.0), (38.0, 150.0, 128.0)),
    "green": tuple((float(b), float(g), float(r)) for b, g, r in _LEAF_GREENS_BGR),
    "dark_green": ((30.0, 80.0, 36.0), (38.0, 92.0, 46.0), (28.0, 68.0, 30.0)),
}
_PURPLE_BGR = (110.0, 45.0, 120.0)


def _wide_leaf_colour(rng: np.random.Generator, family: str) -> tuple[float, float, float]:
    """One leaf's albedo in a plant's colour family ("purple" blends a green with purple, 30–70 %)."""
    if family == "purple":
        green = np.asarray(_PALETTES_BGR["green"][int(rng.integers(len(_PALETTES_BGR["green"])))])
        base = green + float(rng.uniform(0.3, 0.7)) * (np.asarray(_PURPLE_BGR) - green)
    else:
        options = _PALETTES_BGR[family]
        base = np.asarray(options[int(rng.integers(len(options)))])
    base = base * rng.uniform(0.9, 1.1) + rng.normal(0, 4, 3)
    return (float(base[0]), float(base[1]), float(base[2]))


def _point_on_midrib(leaf: LeafSpec, x_m: float) -> np.ndarray:
    """World point of the midrib `x_m` along it (the leaf surface at y = 0; see `sample_leaf`)."""
    local = np.array([x_m, 0.0, -leaf.droop_per_m * x_m * x_m], np.float32)
    rot = _rotation(leaf.azimuth_rad, leaf.elevation_rad, leaf.roll_rad)
    return np.asarray(rot @ local + np.asarray(leaf.base_m, np.float32), np.float64)


def _curl(rng: np.random.Generator, lvl: _WideLevel) -> dict[str, object]:
    return dict(droop_per_m=float(rng.uniform(*lvl.droop_per_m)), cup_per_m=float(rng.uniform(*lvl.cup_per_m)),
                roll_rad=float(rng.normal(0, 0.2)))


def _within_curl_limits(leaf: LeafSpec) -> LeafSpec:
    """Keep curl and droop to shapes the parametric surface represents: the edges rise at most 40 % of
    the half-width and the tip falls at most half the length (steeper, the grid-sampled sheet would
    stretch beyond the renderer's hole-free spacing and stop looking like a leaf)."""
    cup_limit, droop_limit = 0.4 / leaf.half_width_m, 0.5 / leaf.length_m
    return replace(leaf, cup_per_m=float(np.clip(leaf.cup_per_m, -cup_limit, cup_limit)),
                   droop_per_m=float(min(leaf.droop_per_m, droop_limit)))


def _tomato_leaf(
    rng: np.random.Generator, first_id: int, base: np.ndarray, azimuth: float, parent_id: int, plant: int,
    family: str, lvl: _WideLevel,
) -> tuple[list[LeafSpec], list[TubeSpec]]:
    """A tomato leaf: a rachis with a terminal leaflet, 3–5 lateral pairs and small intercalary leaflets.

    Leaflets are 20–70 mm long and 15–34 mm wide (the intercalary ones 15–17 mm), deeply serrated.
    """
    rachis_len = float(rng.uniform(0.12, 0.24))
    elev = float(rng.uniform(0.05, 0.4))
    direction = np.array([np.cos(azimuth) * np.cos(elev), np.sin(azimuth) * np.cos(elev), np.sin(elev)])
    tip = base + direction * rachis_len - np.array([0, 0, rng.uniform(0.0, 0.03)])
    ctrl = base + direction * rachis_len * 0.5 + np.array([0, 0, rng.uniform(0.005, 0.02)])
    colour = (62.0, 130.0, 100.0)
    tubes = [TubeSpec(_t3(base), _t3(ctrl), _t3(tip), float(rng.uniform(0.0012, 0.0022)), colour, plant)]
    leaflets: list[LeafSpec] = []
    leaf_colour = np.asarray(_wide_leaf_colour(rng, family))
    teeth, serration = int(rng.integers(7, 15)), float(rng.uniform(0.12, 0.3))
    next_id = first_id

    def leaflet(at: np.ndarray, ang: float, length_m: float, width_m: float) -> None:
        nonlocal next_id
        stalk = float(rng.uniform(0.003, 0.01))
        leaf_base = at + np.array([np.cos(ang), np.sin(ang), 0.0]) * stalk + np.array([0, 0, 0.002])
        tubes.append(TubeSpec(_t3(at), _t3((at + leaf_base) / 2), _t3(leaf_base), 0.0009, colour, plant))
        tint = leaf_colour * rng.uniform(0.94, 1.06, 3)
        leaflets.append(_within_curl_limits(LeafSpec(
            instance_id=next_id, base_m=_t3(leaf_base), azimuth_rad=float(ang),
            elevation_rad=float(rng.uniform(-0.05, 0.35)), length_m=length_m, half_width_m=width_m / 2,
            shape=str(rng.choice(["ovate", "elliptic", "lanceolate"], p=[0.6, 0.25, 0.15])),
            teeth=teeth, serration=serration, colour_bgr=(float(tint[0]), float(tint[1]), float(tint[2])),
            texture_seed=int(rng.integers(2**31)), compound_parent=parent_id, plant=plant,
            **_curl(rng, lvl),  # type: ignore[arg-type]
        )))
        next_id += 1

    length = float(rng.uniform(0.04, 0.07))
    leaflet(tip, azimuth, length, float(rng.uniform(0.018, 0.034)))  # terminal leaflet
    pairs = int(rng.integers(3, 6))
    for k in range(pairs):
        t = 0.25 + 0.6 * k / (pairs - 1)
        at = (1 - t) ** 2 * base + 2 * (1 - t) * t * ctrl + t**2 * tip
        for sign in (-1.0, 1.0):
            length = float(rng.uniform(0.025, 0.06))
            width = min(float(rng.uniform(0.015, 0.032)), 0.6 * length)
            leaflet(at, azimuth + sign * float(rng.uniform(0.9, 1.35)), length, width)
        if k + 1 < pairs and rng.random() < 0.5:  # an intercalary leaflet between two pairs
            t_mid = t + 0.3 / (pairs - 1)
            at = (1 - t_mid) ** 2 * base + 2 * (1 - t_mid) * t_mid * ctrl + t_mid**2 * tip
            sign = float(rng.choice([-1.0, 1.0]))
            leaflet(at, azimuth + sign * float(rng.uniform(1.1, 1.5)), float(rng.uniform(0.02, 0.03)),
                    float(rng.uniform(0.015, 0.017)))
    return leaflets, tubes


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _wide_plant(
    rng: np.random.Generator, lvl: _WideLevel, plant: int, soil_m: np.ndarray, first_id: int,
    n_simple: int, n_tomato: int, stem_top_m: float,
) -> tuple[list[LeafSpec], list[TubeSpec]]:
    """One whole plant on the stem at `soil_m` (the centre of its pot's soil): leaves, petioles, rachises."""
    family = str(rng.choice(["yellow_green", "green", "dark_green", "purple"], p=[0.2, 0.4, 0.25, 0.15]))
    stem_colour = (70.0, 140.0, 120.0)
    tubes = [TubeSpec(_t3(soil_m), _t3(soil_m + [0.005, -0.004, stem_top_m / 2]), _t3(soil_m + [0, 0, stem_top_m]),
                      float(rng.uniform(0.003, 0.005)), stem_colour, plant)]
    leaves: list[LeafSpec] = []
    next_id = first_id
    az0 = float(rng.uniform(0, 2 * np.pi))
    n_attach = n_simple + n_tomato
    tomato_slots = set(rng.permutation(n_attach)[:n_tomato].tolist())
    for k in range(n_attach):
        azimuth = az0 + k * 2.39996 + float(rng.normal(0, 0.25))
        height = stem_top_m * (0.35 + 0.65 * (k + 1) / n_attach) + float(rng.normal(0, 0.01))
        attach = soil_m + np.array([0.0, 0.0, height])
        petiole = float(rng.uniform(0.015, 0.05))
        base = attach + np.array([np.cos(azimuth), np.sin(azimuth), 0.0]) * petiole + np.array(
            [0, 0, rng.uniform(-0.005, 0.015)])
        if k in tomato_slots:
            leaflets, more = _tomato_leaf(rng, next_id, base, azimuth, 1000 * (plant + 1) + k, plant, family, lvl)
            leaves.extend(leaflets)
            tubes.extend(more)
            next_id += len(leaflets)
        else:
            leaves.append(_within_curl_limits(_simple_leaf(
                rng, next_id, base, azimuth, float(rng.uniform(0.8, 1.2)), plant=plant,
                colour_bgr=_wide_leaf_colour(rng, family), **_curl(rng, lvl))))
            next_id += 1
        ctrl = (attach + base) / 2 + np.array([0, 0, 0.01])
        tubes.append(TubeSpec(_t3(attach), _t3(ctrl), _t3(base), float(rng.uniform(0.0015, 0.0028)), stem_colour, plant))
    return leaves, tubes


def _overhang(
    rng: np.random.Generator, below: LeafSpec, neighbour: PotSpec, stem_top_m: float, instance_id: int,
    family: str, lvl: _WideLevel,
) -> tuple[LeafSpec, TubeSpec] | None:
    """A leaf of `neighbour`'s plant whose midrib passes 5–15 cm straight above `below`'s midrib centre.

    None when the neighbour stands too close for its leaf to reach over from its own stem.
    """
    target = _point_on_midrib(below, 0.5 * below.length_m)
    stem_xy = np.asarray(neighbour.centre_m[:2], np.float64)
    to_target = target[:2] - stem_xy
    dist = float(np.linalg.norm(to_target))
    d = to_target / max(dist, 1e-9)
    length = float(rng.uniform(0.08, 0.14))
    elev, droop = float(rng.uniform(-0.05, 0.15)), float(rng.uniform(1.0, 4.0))
    above_m = float(rng.uniform(0.05, 0.15))
    for frac in (float(rng.uniform(0.5, 0.8)), 0.4, 0.3):
        x = length * frac
        horiz = x * np.cos(elev) + droop * x * x * np.sin(elev)
        if dist - horiz >= 0.015:  # room for a petiole from the neighbour's stem
            break
    else:
        return None
    rise = x * np.sin(elev) - droop * x * x * np.cos(elev)
    base = np.array([*(target[:2] - d * horiz), target[2] + above_m - rise])
    leaf = _simple_leaf(rng, instance_id, base, float(np.arctan2(d[1], d[0])), 1.0, length_m=length,
                        elevation_rad=elev, droop_per_m=droop, roll_rad=0.0, cup_per_m=float(rng.uniform(-4, 6)),
                        colour_bgr=_wide_leaf_colour(rng, family), plant=neighbour.plant)
    attach = np.array([stem_xy[0], stem_xy[1], min(base[2], neighbour.centre_m[2] + stem_top_m)])
    ctrl = (attach + base) / 2 + np.array([0, 0, 0.02])
    return leaf, TubeSpec(_t3(attach), _t3(ctrl), _t3(base), float(rng.uniform(0.0018, 0.003)),
                          (70.0, 140.0, 120.0), neighbour.plant)


def _tilt_about_xy_deg(tilt_deg: float, azimuth_rad: float) -> tuple[float, float]:
    """Rotations about camera x and y (as `render.camera_for_world` applies them) that tilt the optical
    axis exactly `tilt_deg` from straight down, towards `azimuth_rad` in world XY."""
    s = np.sin(np.radians(tilt_deg))
    ay = np.arcsin(s * np.cos(azimuth_rad))
    ax = np.arcsin(s * np.sin(azimuth_rad) / np.cos(ay))
    return float(np.degrees(ax)), float(np.degrees(ay))


def _aimed_offset(tilt_xy_deg: tuple[float, float], height_m: float, aim_m: np.ndarray) -> tuple[float, float]:
    """Camera XY that puts the tilted optical axis through `aim_m` (the gantry centres the plant)."""
    ax, ay = np.radians(tilt_xy_deg)
    axis = np.array([np.sin(ay), np.sin(ax) * np.cos(ay), -np.cos(ax) * np.cos(ay)])
    t = (height_m - aim_m[2]) / -axis[2]
    return float(aim_m[0] - t * axis[0]), float(aim_m[1] - t * axis[1])


def _wide_world(seed: int, difficulty: str) -> PlantWorld:
    """A scene of the wider levels: the target plant, neighbours, furniture, camera and light."""
    lvl = _WIDE_LEVELS[difficulty]
    rng = np.random.default_rng([seed, _WIDE_STREAM[difficulty]])
    pot_radius = float(rng.uniform(0.06, 0.09))
    pot_height = float(rng.uniform(0.1, 0.14))
    ground_z = -pot_height
    stem_top = float(rng.uniform(0.1, 0.22))
    leaves, tubes = _wide_plant(rng, lvl, 0, np.zeros(3), 1, int(rng.integers(*lvl.simple_leaves)),
                                int(rng.integers(*lvl.tomato_leaves)), stem_top)
    # Neighbours in their own pots on the same ground, not overlapping any other pot.
    pots: list[PotSpec] = []
    footprints = [(0.0, 0.0, pot_radius + POT_RIM_WIDTH_M)]
    neighbour_stems: list[float] = []
    for j in range(int(rng.integers(*lvl.neighbour_plants))):
        radius, height = float(rng.uniform(0.05, 0.085)), float(rng.uniform(0.09, 0.16))
        for _ in range(30):
            ang = float(rng.uniform(0, 2 * np.pi))
            dist = pot_radius + radius + 2 * POT_RIM_WIDTH_M + float(rng.uniform(0.01, 0.1))
            cx, cy = dist * np.cos(ang), dist * np.sin(ang)
            if all(np.hypot(cx - x, cy - y) >= r + radius + POT_RIM_WIDTH_M + 0.005 for x, y, r in footprints):
                break
        else:
            continue
        pot = PotSpec((float(cx), float(cy), ground_z + height), radius, height, j + 1)
        n_stem = float(rng.uniform(0.15, 0.32))
        more_leaves, more_tubes = _wide_plant(rng, lvl, j + 1, np.asarray(pot.centre_m), len(leaves) + 1,
                                              int(rng.integers(4, 9)), int(rng.integers(0, 2)), n_stem)
        leaves += more_leaves
        tubes += more_tubes
        pots.append(pot)
        footprints.append((pot.centre_m[0], pot.centre_m[1], radius + POT_RIM_WIDTH_M))
        neighbour_stems.append(n_stem)
    # Overhangs: a neighbour's leaf 5–15 cm straight above one of the target's leaves.
    overhangs = 0
    if pots:
        own = [leaf for leaf in leaves if leaf.plant == 0 and leaf.length_m >= 0.03]
        for _ in range(int(rng.integers(*lvl.overhangs))):
            below = own[int(rng.integers(len(own)))]
            centre = _point_on_midrib(below, 0.5 * below.length_m)
            j = int(np.argmin([np.hypot(p.centre_m[0] - centre[0], p.centre_m[1] - centre[1]) for p in pots]))
            family = str(rng.choice(["yellow_green", "green", "dark_green", "purple"]))
            made = _overhang(rng, below, pots[j], neighbour_stems[j], len(leaves) + 1, family, lvl)
            if made is not None:
                leaves.append(made[0])
                tubes.append(made[1])
                overhangs += 1
    # Background and its solids.
    background = str(rng.choice(list(lvl.backgrounds)))
    solids: list[SolidBox] = []
    floor_z: float | None = None
    if background == "seedling_tray":
        solids += seedling_tray(rng, ground_z, footprints)
    elif background == "bench":
        boxes, floor_z = bench(rng, ground_z, footprints)
        solids += boxes
    labels: list[LabelSpec] = []
    for _ in range(int(rng.integers(*lvl.labels))):
        where = int(rng.integers(len(pots) + 1))
        if where == 0:
            cx, cy, cz, radius = 0.0, 0.0, 0.0, pot_radius
        else:
            pot = pots[where - 1]
            cx, cy, cz, radius = *pot.centre_m, pot.radius_m
        ang, r = float(rng.uniform(0, 2 * np.pi)), radius * float(rng.uniform(0.45, 0.8))
        boxes, label = label_stake(rng, (cx + r * np.cos(ang), cy + r * np.sin(ang), cz), len(solids) + 1)
        solids += boxes
        labels.append(label)
    # Camera: the range is to the highest leaf near the target; a tilted camera still aims at the plant.
    # The camera also keeps 0.25 m above every leaf near the target (neighbours' overhangs included).
    near = [leaf for leaf in leaves if np.hypot(leaf.base_m[0], leaf.base_m[1]) < 0.25]
    range_m = float(rng.uniform(*lvl.range_m))
    camera_height = max(_top_m([leaf for leaf in leaves if leaf.plant == 0]) + range_m, _top_m(near) + 0.25)
    tilt_deg, tilt_az = float(rng.uniform(*lvl.tilt_deg)), float(rng.uniform(0, 2 * np.pi))
    tilt_xy = _tilt_about_xy_deg(tilt_deg, tilt_az)
    aim = np.array([rng.normal(0, 0.015), rng.normal(0, 0.015), 0.5 * stem_top])
    light = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), 1.0])
    light /= np.linalg.norm(light)
    warm = float(rng.uniform(-0.15, 0.15))
    return PlantWorld(
        seed=seed,
        difficulty=difficulty,
        leaves=leaves,
        tubes=tubes,
        pot_radius_m=pot_radius,
        pot_height_m=pot_height,
        soil_colour_bgr=_soil_colour(rng),
        background=background,
        light_dir=(float(light[0]), float(light[1]), float(light[2])),
        gain=float(rng.uniform(0.7, 1.3)),
        colour_temperature_bgr=(1.0 - warm, 1.0, 1.0 + warm),
        shadow_strength=float(rng.uniform(0.2, 0.5)),
        noise_sigma=float(rng.uniform(*lvl.noise_sigma)),
        camera_height_m=camera_height,
        camera_tilt_deg=tilt_xy,
        camera_offset_m=_aimed_offset(tilt_xy, camera_height, aim),
        extra={"range_m": range_m, "tilt_deg": tilt_deg, "tilt_azimuth_deg": float(np.degrees(tilt_az)),
               "overhangs": float(overhangs)},
        solids=solids,
        pots=pots,
        labels=labels,
        pose_reported=bool(rng.random() < lvl.pose_reported),
        floor_z_m=floor_z,
        blur_sigma_px=float(rng.uniform(*lvl.blur_sigma_px)),
        specular_strength=float(rng.uniform(*lvl.specular)),
        specular_exponent=float(rng.uniform(15.0, 60.0)),
        leaf_shadow_strength=float(rng.uniform(*lvl.leaf_shadow)),
    )
