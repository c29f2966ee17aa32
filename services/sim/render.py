"""Render a rectified stereo pair of a PlantWorld, with per-pixel ground truth, by point splatting.

Leaf and tube surfaces are dense point samples (see `plant.py`); each camera keeps, per pixel,
the nearest point (one `np.minimum.at` over a packed depth|index key). Backgrounds (pot soil,
pot rim, seedling tray or bed soil) are ray-plane intersections with world-space textures, so
both cameras see the same surface and stereo matching behaves as on a real rig. Shading is
Lambertian (view independent, again for stereo consistency); shadows are cast on the ground.

Most of a render does not change between two renders of the same world: the ground textures and
the sensor noise are per-world deterministic, the surface samples and their shading change only
with the camera's height (the sample spacing follows it) and the camera rays only with the
calibration and the camera's rotation. A `WorldRenderCache` keeps them, so a gantry imaging a
plant again (or a retry) pays only for what its pose changes; a render through the cache is bit
for bit the render without it (`tests/unit/test_sim_render_cache.py`).

A cold render is kept cheap without changing a bit of it (`tests/unit/test_sim_render_speed.py`):
images are composed per colour plane and by flat pixel index, the ground textures and shadows are
built only over the texel box the cameras look up, the soil plane is met only inside the pot's
image box, and the ground truth the sim service never sends is formed on first access.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from services.sim.furniture import POT_RIM_WIDTH_M, label_texture
from services.sim.plant import (
    KIND_LEAF,
    KIND_STEM,
    PlantWorld,
    SurfacePoints,
    generate_world,
    sample_leaf,
    sample_tube,
)
from shared.calibration import StereoCalibration

__all__ = ["CameraExtrinsics", "RenderedPair", "WorldRenderCache", "camera_for_world", "load_pair", "render_pair",
           "render_seeded", "world_points"]

_INDEX_BITS = 26
_INDEX_MASK = (1 << _INDEX_BITS) - 1
_DEPTH_QUANTUM_M = 2e-5  # packed depth resolution; far below any stereo error
_EMPTY = np.iinfo(np.int64).max


@dataclass(frozen=True)
class CameraExtrinsics:
    """Left camera pose: world point = rotation @ camera point + centre."""

    rotation: np.ndarray  # (3, 3) camera → world
    centre_m: np.ndarray  # (3,)

    def to_camera(self, xyz_world: np.ndarray) -> np.ndarray:
        return ((xyz_world - self.centre_m) @ self.rotation).astype(np.float32, copy=False)


_LAZY_FIELDS = ("stem_mask", "normals", "edge_mm", "midrib_mm", "points_cam_m")


class RenderedPair:
    """A rendered pair and the left camera's per-pixel ground truth.

    The images, depth and labels (what the sim service sends) are formed with the pair; the rest of
    the ground truth (`_LAZY_FIELDS`) on first access, all of it at once, from what the render kept
    for it (the same arrays either way: `tests/unit/test_sim_render_cache.py`). A read-only pair's
    late fields are read-only too. Thread-safe."""

    FIELDS = ("left_bgr", "right_bgr", "depth_m", "labels", *_LAZY_FIELDS)

    left_bgr: np.ndarray  # uint8 (H, W, 3)
    right_bgr: np.ndarray
    depth_m: np.ndarray  # float32 (H, W): true depth of the visible surface (background too)
    labels: np.ndarray  # uint16 (H, W): leaf instance of the visible surface, 0 otherwise

    def __init__(self, left_bgr: np.ndarray, right_bgr: np.ndarray, depth_m: np.ndarray, labels: np.ndarray,
                 stem_mask: np.ndarray | None = None, normals: np.ndarray | None = None,
                 edge_mm: np.ndarray | None = None, midrib_mm: np.ndarray | None = None,
                 points_cam_m: np.ndarray | None = None, *,
                 later: Callable[[], dict[str, np.ndarray]] | None = None) -> None:
        self.left_bgr, self.right_bgr, self.depth_m, self.labels = left_bgr, right_bgr, depth_m, labels
        given = {"stem_mask": stem_mask, "normals": normals, "edge_mm": edge_mm, "midrib_mm": midrib_mm,
                 "points_cam_m": points_cam_m}
        self._late: dict[str, np.ndarray] = {k: v for k, v in given.items() if v is not None}
        if later is None and len(self._late) != len(_LAZY_FIELDS):
            raise ValueError("a RenderedPair needs every field or a `later` that forms the missing ones")
        self._later = later if len(self._late) != len(_LAZY_FIELDS) else None
        self._read_only = False
        self._lock = threading.Lock()

    def _field(self, name: str) -> np.ndarray:
        if self._later is not None:
            with self._lock:
                if self._later is not None:
                    for key, array in self._later().items():
                        self._late.setdefault(key, array)
                        if self._read_only:
                            self._late[key].flags.writeable = False
                    self._later = None
        return self._late[name]

    stem_mask = property(lambda self: self._field("stem_mask"), doc="bool (H, W): stems, petioles, rachises")
    normals = property(lambda self: self._field("normals"),
                       doc="float32 (H, W, 3): camera-frame unit normal of the visible surface")
    edge_mm = property(lambda self: self._field("edge_mm"),
                       doc="float32 (H, W): distance to the visible leaf's true outline (mm), NaN off leaves")
    midrib_mm = property(lambda self: self._field("midrib_mm"),
                         doc="float32 (H, W): distance across the visible leaf to its midrib (mm), NaN off leaves")
    points_cam_m = property(lambda self: self._field("points_cam_m"),
                            doc="float32 (H, W, 3): camera-frame point of the visible surface")

    def arrays(self) -> dict[str, np.ndarray]:
        """Every field by name (forming the late ones)."""
        return {name: getattr(self, name) for name in self.FIELDS}

    def __getstate__(self) -> dict[str, object]:  # pickles as its arrays (the late ones formed)
        return {"arrays": self.arrays(), "read_only": self._read_only}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state["arrays"])  # type: ignore[misc]
        if state["read_only"]:
            self.set_read_only()

    def set_read_only(self) -> None:
        """Make every array read-only, the late ones too once formed."""
        with self._lock:
            self._read_only = True
            for array in (self.left_bgr, self.right_bgr, self.depth_m, self.labels, *self._late.values()):
                if array.flags.writeable:
                    array.flags.writeable = False


def camera_for_world(world: PlantWorld) -> CameraExtrinsics:
    """The imaging pose a gantry takes above this plant: looking down, slightly tilted."""
    down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    ax, ay = np.radians(world.camera_tilt_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    centre = np.array([world.camera_offset_m[0], world.camera_offset_m[1], world.camera_height_m])
    return CameraExtrinsics((down @ rx @ ry).astype(np.float32), centre.astype(np.float32))


def world_points(world: PlantWorld, camera: CameraExtrinsics, fx: float) -> SurfacePoints:
    """Sample the plant finely enough that no pixel of `camera` falls between samples."""
    parts = []
    for leaf in world.leaves:
        near = float(camera.centre_m[2]) - (leaf.base_m[2] + 0.6 * leaf.length_m)
        parts.append(sample_leaf(leaf, 0.7 * max(near, 0.08) / fx))
    for i, tube in enumerate(world.tubes):
        near = float(camera.centre_m[2]) - max(tube.start_m[2], tube.end_m[2])
        parts.append(sample_tube(tube, 0.7 * max(near, 0.08) / fx, world.seed + i))
    return SurfacePoints(*(np.concatenate([getattr(p, f) for p in parts]) for f in SurfacePoints.__dataclass_fields__))


def _splat_pair(cam_xyz: np.ndarray, calib: StereoCalibration,
                sides: tuple[tuple[float, float], ...]) -> list[np.ndarray]:
    """Per camera (its shift along camera x and its u offset), per pixel, the packed key (depth |
    point index) of the nearest point; _EMPTY if none.

    The cameras differ in x only, so a point's depth, row and key are formed once: each the same
    float32 arithmetic as on the camera's own shifted points (y - 0 and z - 0 are y and z)."""
    z = cam_xyz[:, 2]
    ok = z > 0.02
    if ok.all():  # the common case: no copies
        idx = np.arange(len(z))
        x, y = cam_xyz[:, 0], cam_xyz[:, 1]
    else:
        idx = np.nonzero(ok)[0]
        z, x, y = z[ok], cam_xyz[ok, 0], cam_xyz[ok, 1]
    v = np.rint(calib.fy * y / z + calib.cy).astype(np.int64)
    v_in = (v >= 0) & (v < calib.height)
    key = (np.rint(z / _DEPTH_QUANTUM_M).astype(np.int64) << _INDEX_BITS) | idx
    row = v * calib.width
    bufs = []
    for shift_m, u_offset_px in sides:
        x_side = x - np.float32(shift_m) if shift_m else x  # x - 0 is x
        u_f = calib.fx * x_side / z + calib.cx
        if u_offset_px:
            u_f += u_offset_px
        u = np.rint(u_f).astype(np.int64)  # (+ 0.0 could only turn a -0.0 into 0.0: the same integer)
        inb = v_in & (u >= 0) & (u < calib.width)
        buf = np.full(calib.width * calib.height, _EMPTY, np.int64)
        if inb.all():
            np.minimum.at(buf, row + u, key)
        else:
            np.minimum.at(buf, row[inb] + u[inb], key[inb])
        bufs.append(buf)
    return bufs


_NOISE_ROWS = 64  # rows of noise drawn at a time


def _normal_f32(rng: np.random.Generator, sigma: float, shape: tuple[int, int, int]) -> np.ndarray:
    """`rng.normal(0.0, sigma, shape).astype(np.float32)`: the same numbers from the same draws.
    numpy's normal is `0.0 + sigma * standard_normal` (adding 0.0 changes no product; a -0.0 would
    become 0.0, which no sum with it can tell apart), and standard normals drawn a block of rows at
    a time continue one stream; the blocks keep the float64 draws small (and out of fresh memory)."""
    out = np.empty(shape, np.float32)
    for r0 in range(0, shape[0], _NOISE_ROWS):
        block = rng.standard_normal((min(_NOISE_ROWS, shape[0] - r0), *shape[1:]))
        np.multiply(block, sigma, out=out[r0:r0 + block.shape[0]], casting="same_kind")
    return out


def _noise_texture(rng: np.random.Generator, size: int, octaves: tuple[tuple[int, float], ...]) -> np.ndarray:
    tex = np.zeros((size, size), np.float32)
    for cells, amp in octaves:
        n = rng.standard_normal((cells, cells)).astype(np.float32)
        tex += amp * cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC)
    return tex


_GROUND_EXTENT_M = 1.0  # textures cover ±0.5 m around the pot
_GROUND_RES = 2048


_Planes = tuple[np.ndarray, np.ndarray, np.ndarray]  # one (H, W) float32 array per colour, B, G, R


_TILE = 128  # texels: lazily built textures are built a block of these at a time
_FINE_SOIL = ((16, 14.0), (64, 10.0), (256, 12.0), (1024, 14.0))  # (noise cells, amplitude) octaves
_Box = tuple[int, int, int, int]  # texel columns x0:x1 and rows y0:y1


def _resize_region(grid: np.ndarray, box: _Box, interpolation: int) -> np.ndarray:
    """`cv2.resize(grid, (_GROUND_RES, _GROUND_RES), interpolation)[y0:y1, x0:x1]` without the rest.

    The texture grid is a whole multiple of the noise grid, so a crop of the noise grid with three
    cells of margin (the cubic kernel reaches two) resizes to the same texels, bit for bit (checked
    in the tests for every grid size used)."""
    cells = grid.shape[0]
    k = _GROUND_RES // cells
    x0, x1, y0, y1 = box
    s0x, s1x = max(x0 // k - 3, 0), min(-(-x1 // k) + 3, cells)
    s0y, s1y = max(y0 // k - 3, 0), min(-(-y1 // k) + 3, cells)
    out = cv2.resize(grid[s0y:s1y, s0x:s1x], ((s1x - s0x) * k, (s1y - s0y) * k), interpolation=interpolation)
    return out[y0 - s0y * k:y1 - s0y * k, x0 - s0x * k:x1 - s0x * k]


def _noise_region(octaves: list[tuple[np.ndarray, float]], box: _Box) -> np.ndarray:
    """`_noise_texture` over a texel box, from its octaves' noise grids (drawn beforehand, in order)."""
    x0, x1, y0, y1 = box
    tex = np.zeros((y1 - y0, x1 - x0), np.float32)
    for grid, amp in octaves:
        tex += amp * _resize_region(grid, box, cv2.INTER_CUBIC)
    return tex


def _draw_octaves(rng: np.random.Generator, octaves: tuple[tuple[int, float], ...]) -> list[tuple[np.ndarray, float]]:
    return [(rng.standard_normal((cells, cells)).astype(np.float32), amp) for cells, amp in octaves]


_MapPair = tuple[np.ndarray, np.ndarray]  # float32 texel coordinates (x, y) of a look-up, any shape
_COVER_MARGIN = 32  # texels (16 mm) built beyond what a render needs: a nearby pose then needs no rebuild


class _LazyPlanes:
    """float32 planes over a box of the world-XY texture grid, built where renders look them up
    (`cover`): what no camera sees is never built. `build(box)` gives each plane's values over a
    texel box, the values a whole-grid build has there; a cover beyond the box builds the box that
    holds both anew. Planes built whole at once pass `built`."""

    def __init__(self, build: Callable[[_Box], list[np.ndarray]] | None = None,
                 built: tuple[np.ndarray, ...] | None = None) -> None:
        self._build = build
        self.box: _Box | None = None
        self.planes: tuple[np.ndarray, ...] = ()
        if built is not None:
            self.box, self.planes = (0, _GROUND_RES, 0, _GROUND_RES), built

    def cover(self, maps: list[_MapPair]) -> None:
        """Build every texel a bilinear look-up at these coordinates can read (remap rounds a
        coordinate to 1/32 texel and reads the texel after it; two texels of margin hold both).
        Coordinates outside the grid (border reflection can read anywhere) or NaN build it whole."""
        lo_x = min(float(mx.min()) for mx, _ in maps)
        hi_x = max(float(mx.max()) for mx, _ in maps)
        lo_y = min(float(my.min()) for _, my in maps)
        hi_y = max(float(my.max()) for _, my in maps)
        if not (lo_x >= 0 and lo_y >= 0 and hi_x <= _GROUND_RES - 1 and hi_y <= _GROUND_RES - 1):
            self.cover_all()
            return
        need = (int(lo_x) - 2, int(hi_x) + 3, int(lo_y) - 2, int(hi_y) + 3)
        if self.box is not None:
            x0, x1, y0, y1 = self.box
            if x0 <= need[0] and need[1] <= x1 and y0 <= need[2] and need[3] <= y1:
                return
            need = (min(need[0], x0), max(need[1], x1), min(need[2], y0), max(need[3], y1))
        m = _COVER_MARGIN
        self._make((max(need[0] - m, 0), min(need[1] + m, _GROUND_RES), max(need[2] - m, 0), min(need[3] + m, _GROUND_RES)))

    def cover_all(self) -> None:
        if self.box != (0, _GROUND_RES, 0, _GROUND_RES):
            self._make((0, _GROUND_RES, 0, _GROUND_RES))

    def _make(self, box: _Box) -> None:
        assert self._build is not None
        self.planes = tuple(self._build(box))
        self.box = box

    def sample(self, indices: range, mx: np.ndarray, my: np.ndarray, border: int,
               local: dict[tuple[int, int], _MapPair] | None = None) -> list[np.ndarray]:
        """`cv2.remap` of whole-grid planes `indices` at (mx, my), from the box (covered beforehand).

        The box's origin is a whole texel: coordinates less it are exact in float32, and remap's
        fixed-point position (round(32 x)) moves by 32 times it, so every tap and weight is the one
        on the whole grid; taps past the grid's edge are at the box's edge too (the box ends there).
        `local` keeps the shifted coordinates by origin for other look-ups at the same (mx, my)."""
        assert self.box is not None
        x0, _, y0, _ = self.box
        if x0 or y0:
            shifted = None if local is None else local.get((x0, y0))
            if shifted is None:
                shifted = (mx - np.float32(x0), my - np.float32(y0))
                if local is not None:
                    local[(x0, y0)] = shifted
            mx, my = shifted
        return [cv2.remap(self.planes[i], mx, my, cv2.INTER_LINEAR, borderMode=border) for i in indices]


class _GroundTextures(_LazyPlanes):
    """World-XY albedo textures for the pot soil and for the ground around the pot, B, G, R planes each.

    Built one colour plane at a time: the same float32 sums, element for element, as filling a BGR
    image and adding each (2-D) noise layer across its channels, at a fraction of the cost (a
    broadcast over a last axis of three runs numpy's slowest loops). The noise grids are drawn up
    front in the order the whole-grid build drew them; the soil and tray grounds are then built
    only where a camera looks (`cover`), the wider levels' grounds whole."""

    def __init__(self, world: PlantWorld) -> None:
        rng = np.random.default_rng(world.seed ^ 0x5EED)
        self.world = world
        self._fine = _draw_octaves(rng, _FINE_SOIL)
        # Perlite specks: small bright blobs that real potting soil is full of.
        self._specks = (rng.random((_GROUND_RES // 4, _GROUND_RES // 4)) > 0.985).astype(np.float32)
        if world.background in _WIDE_GROUNDS:
            soil = self._soil((0, _GROUND_RES, 0, _GROUND_RES))
            wide = np.clip(_WIDE_GROUNDS[world.background](rng, cv2.merge(soil)), 0, 255)
            for plane in soil:
                np.clip(plane, 0, 255, out=plane)
            super().__init__(built=(*soil, *cv2.split(wide)))
            return
        self._ground = _draw_octaves(rng, ((512, 6.0),) if world.background == "tray" else ((128, 8.0), (1024, 10.0)))
        super().__init__(build=self._region)

    @property
    def soil(self) -> _Planes:
        """The whole soil texture's planes (after `cover_all`)."""
        assert self.box == (0, _GROUND_RES, 0, _GROUND_RES)
        return _as_planes(self.planes[:3])

    def sample_soil(self, mx: np.ndarray, my: np.ndarray,
                    local: dict[tuple[int, int], _MapPair] | None = None) -> list[np.ndarray]:
        return self.sample(range(3), mx, my, cv2.BORDER_REFLECT, local)

    def sample_ground(self, mx: np.ndarray, my: np.ndarray,
                      local: dict[tuple[int, int], _MapPair] | None = None) -> list[np.ndarray]:
        return self.sample(range(3, 6), mx, my, cv2.BORDER_REFLECT, local)

    def _soil(self, box: _Box) -> list[np.ndarray]:
        noise = _noise_region(self._fine, box)
        specks = _resize_region(self._specks, box, cv2.INTER_LINEAR)
        specks *= 150.0
        return [np.add(np.add(np.float32(c), noise), specks) for c in self.world.soil_colour_bgr]

    def _region(self, box: _Box) -> list[np.ndarray]:
        soil = self._soil(box)
        if self.world.background == "tray":
            x0, x1, y0, y1 = box
            coords = (np.arange(_GROUND_RES) / _GROUND_RES) * _GROUND_EXTENT_M
            cell = 0.045
            wall = (np.abs(((coords / cell) % 1.0) - 0.5) > 0.42).astype(np.float32)
            walls = np.maximum(wall[None, x0:x1], wall[y0:y1, None])
            cells = 1 - walls
            cell_noise = _noise_region(self._ground, box)
            ground = []
            for soil_c, wall_c in zip(soil, (34.0, 34.0, 38.0), strict=True):
                plane = walls * (np.float32(wall_c) + 12.0)
                plane += cells * (soil_c * 0.8)
                plane += cell_noise
                ground.append(plane)
        else:
            ground_noise = _noise_region(self._ground, box)
            ground = [np.add(soil_c * 0.85, ground_noise) for soil_c in soil]
        for plane in (*soil, *ground):
            np.clip(plane, 0, 255, out=plane)
        return [*soil, *ground]


def _ground_textures(world: PlantWorld) -> _GroundTextures:
    return _GroundTextures(world)


def _as_planes(planes: list[np.ndarray] | tuple[np.ndarray, ...]) -> _Planes:
    b, g, r = planes
    return b, g, r


def _sample_planes(planes: _Planes, mx: np.ndarray, my: np.ndarray, border: int = cv2.BORDER_REFLECT) -> np.ndarray:
    """`_sample` of the BGR image these planes make, (…, 3): the bilinear look-up is per channel, so
    looking up each plane gives the same values (checked bit for bit in the tests)."""
    return cv2.merge([cv2.remap(plane, mx, my, cv2.INTER_LINEAR, borderMode=border) for plane in planes])


def _shadow_map(world: PlantWorld, pts: SurfacePoints, plane_z: float) -> np.ndarray:
    """Ground shadow darkening factor in [0, 1] over the world-XY texture grid."""
    occ = cv2.resize(_occupancy(world, pts, plane_z), (_GROUND_RES, _GROUND_RES), interpolation=cv2.INTER_LINEAR)
    return np.clip(occ, 0, 1) * world.shadow_strength


def _occupancy(world: PlantWorld, pts: SurfacePoints, plane_z: float) -> np.ndarray:
    """The plant's blurred shadow occupancy on the plane z = `plane_z`, a quarter of the texture grid."""
    light = np.asarray(world.light_dir, np.float32)
    sub = pts.xyz[:: 7]
    above = sub[:, 2] > plane_z
    p = sub[above]
    t = (p[:, 2] - plane_z) / light[2]
    sx = p[:, 0] - light[0] * t
    sy = p[:, 1] - light[1] * t
    res = _GROUND_RES // 4
    ix = np.clip(((sx / _GROUND_EXTENT_M + 0.5) * res).astype(np.int32), 0, res - 1)
    iy = np.clip(((sy / _GROUND_EXTENT_M + 0.5) * res).astype(np.int32), 0, res - 1)
    occ: np.ndarray = np.zeros((res, res), np.float32)
    occ[iy, ix] = 1.0
    return cv2.GaussianBlur(cv2.dilate(occ, np.ones((3, 3), np.uint8)), (0, 0), 3.0)


def _shadow_planes(world: PlantWorld, pts: SurfacePoints, plane_z: float) -> _LazyPlanes:
    """`_shadow_map`, built where renders look it up (its blurred occupancy grid now, the rest lazily)."""
    occ = _occupancy(world, pts, plane_z)

    def build(box: _Box) -> list[np.ndarray]:
        return [np.clip(_resize_region(occ, box, cv2.INTER_LINEAR), 0, 1) * world.shadow_strength]

    return _LazyPlanes(build=build)


_RAYS_KEPT = 4  # two cameras × two rotations: a gantry's wrist poses repeat
_rays_lock = threading.Lock()
_rays: OrderedDict[tuple[object, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()


def _camera_rays(
    calib: StereoCalibration, rotation: np.ndarray, u_offset_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel ray (camera frame, unit z), the same ray in the world frame, (H, W, 3) float32 each,
    and the world ray's z kept away from 0 (the ground-plane hits divide by it), (H, W).

    They depend only on the calibration and the camera's rotation, which a gantry repeats at every
    plant, so the last few are kept (read-only: callers share them)."""
    key = (calib, float(u_offset_px), rotation.dtype.str, rotation.tobytes())
    with _rays_lock:
        hit = _rays.get(key)
        if hit is not None:
            _rays.move_to_end(key)
            return hit
    h, w = calib.height, calib.width
    uu = (np.arange(w, dtype=np.float32) - calib.cx - u_offset_px) / calib.fx
    vv = (np.arange(h, dtype=np.float32) - calib.cy) / calib.fy
    rays = np.empty((h, w, 3), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2] = uu[None, :], vv[:, None], 1.0
    rays_w = rays @ rotation.T
    ray_dz = np.where(np.abs(rays_w[..., 2]) > 1e-6, rays_w[..., 2], -1e-6)
    for array in (rays, rays_w, ray_dz):
        array.flags.writeable = False
    with _rays_lock:
        _rays[key] = (rays, rays_w, ray_dz)
        while len(_rays) > _RAYS_KEPT:
            _rays.popitem(last=False)
    return rays, rays_w, ray_dz


def _pot_window(world: PlantWorld, calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float,
                baseline_x_m: float) -> tuple[slice, slice] | None:
    """The image box that holds every pixel whose ray meets the soil plane within the pot's rim
    (None: no such pixel). The rim's square projects to a convex quadrilateral around the rim's
    ellipse; two pixels of margin keep float32 ray round-off (far below a pixel) out of it."""
    reach = world.pot_radius_m + 0.008
    origin = (cam.centre_m + cam.rotation[:, 0] * baseline_x_m).astype(np.float64)
    corners = np.array([[x, y, 0.0] for x in (-reach, reach) for y in (-reach, reach)])
    return _image_box(corners, origin, cam.rotation.astype(np.float64), calib, u_offset_px,
                      near_m=1e-3, margin_px=2)


def _image_box(corners: np.ndarray, origin: np.ndarray, rot: np.ndarray, calib: StereoCalibration,
               u_offset_px: float, *, near_m: float, margin_px: int) -> tuple[slice, slice] | None:
    """The image box (rows, columns) around the projections of world `corners` seen from `origin`
    with camera rotation `rot`, `margin_px` wider on each side; the whole image when a corner lies
    within `near_m` of the camera plane or behind it, None when the box misses the image."""
    h, w = calib.height, calib.width
    c = (corners - origin) @ rot
    if (c[:, 2] <= near_m).any():
        return slice(0, h), slice(0, w)
    u = calib.fx * c[:, 0] / c[:, 2] + calib.cx + u_offset_px
    v = calib.fy * c[:, 1] / c[:, 2] + calib.cy
    c0, c1 = max(int(np.floor(u.min())) - margin_px, 0), min(int(np.ceil(u.max())) + margin_px + 1, w)
    r0, r1 = max(int(np.floor(v.min())) - margin_px, 0), min(int(np.ceil(v.max())) + margin_px + 1, h)
    return None if c0 >= c1 or r0 >= r1 else (slice(r0, r1), slice(c0, c1))


@dataclass
class _GroundHits:
    """Where one camera's pixel rays meet the ground (or, inside the pot's rim, the soil)."""

    depth: np.ndarray  # (H, W) float32 ray parameter = camera depth (the rays have unit z)
    mx: np.ndarray  # (H, W) float32 texel coordinates of the hit
    my: np.ndarray
    win: tuple[slice, slice] | None  # the image box that can see the soil (`_pot_window`)
    in_pot: np.ndarray | None  # over `win`: the soil inside the pot, the rim, either
    on_rim: np.ndarray | None
    use_top: np.ndarray | None


def _ground_hits(world: PlantWorld, calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float,
                 baseline_x_m: float) -> _GroundHits:
    """Only the x and y of the hit points are formed (the texture look-up needs no more); each is the
    same float32 arithmetic as the full point, so the result is too. Every pixel sees the ground
    plane except those inside the pot's rim, which see the soil plane: the soil plane is met only
    inside the image box that can hold them (`_pot_window`), and the selections between the two are
    made there only (each pixel's value is the one a whole-image selection gives)."""
    _, rays_w, ray_dz = _camera_rays(calib, cam.rotation, u_offset_px)
    origin = cam.centre_m + cam.rotation[:, 0] * baseline_x_m
    scale = _GROUND_RES / _GROUND_EXTENT_M

    def hit(plane_z: float, win: tuple[slice, slice] | tuple[()] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rw, dz = rays_w[win], ray_dz[win]
        t = (plane_z - origin[2]) / dz
        return t, origin[0] + rw[..., 0] * t, origin[1] + rw[..., 1] * t

    t, x_ground, y_ground = hit(-world.pot_height_m if world.floor_z_m is None else world.floor_z_m)
    mx = ((x_ground + _GROUND_EXTENT_M / 2) * scale).astype(np.float32, copy=False)
    my = ((y_ground + _GROUND_EXTENT_M / 2) * scale).astype(np.float32, copy=False)
    win = _pot_window(world, calib, cam, u_offset_px, baseline_x_m)
    in_pot = on_rim = use_top = None
    if win is not None:
        t_soil, x_soil, y_soil = hit(0.0, win)
        r_soil = np.hypot(x_soil, y_soil)
        in_pot = r_soil <= world.pot_radius_m
        on_rim = (~in_pot) & (r_soil <= world.pot_radius_m + 0.008)
        use_top = in_pot | on_rim
        np.copyto(t[win], t_soil, where=use_top)
        np.copyto(mx[win], ((x_soil + _GROUND_EXTENT_M / 2) * scale).astype(np.float32, copy=False), where=use_top)
        np.copyto(my[win], ((y_soil + _GROUND_EXTENT_M / 2) * scale).astype(np.float32, copy=False), where=use_top)
    return _GroundHits(t.astype(np.float32, copy=False), mx, my, win, in_pot, on_rim, use_top)


def _cover_background(hits: list[_GroundHits], textures: _GroundTextures,
                      shadows: tuple[_LazyPlanes, _LazyPlanes]) -> None:
    """Build what the cameras' ground look-ups read, for all cameras at once (their boxes overlap)."""
    maps = [(h.mx, h.my) for h in hits]
    textures.cover(maps)  # both textures: the soil coordinates are among these
    shadows[1].cover(maps)
    soil = [(h.mx[h.win], h.my[h.win]) for h in hits if h.win is not None]
    if soil:
        shadows[0].cover(soil)


def _background(
    calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float, hits: _GroundHits,
    textures: _GroundTextures, shadows: tuple[_LazyPlanes, _LazyPlanes], *, want_points: bool = True,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray | None]:
    """Per-pixel background colour (B, G, R planes), camera depth and (when `want_points`) camera-frame
    point for one camera, from its ground hits (covered by `_cover_background`)."""
    mx, my, win = hits.mx, hits.my, hits.win
    local: dict[tuple[int, int], _MapPair] = {}
    colour = textures.sample_ground(mx, my, local)
    (shadow,) = shadows[1].sample(range(1), mx, my, cv2.BORDER_CONSTANT, local)
    if win is not None:
        assert hits.in_pot is not None and hits.on_rim is not None and hits.use_top is not None
        mx_w, my_w = mx[win], my[win]
        local_w: dict[tuple[int, int], _MapPair] = {}
        (sh_soil,) = shadows[0].sample(range(1), mx_w, my_w, cv2.BORDER_CONSTANT, local_w)
        for plane, soil_col in zip(colour, textures.sample_soil(mx_w, my_w, local_w), strict=True):
            ground_col = plane[win]
            top = np.where(hits.in_pot, soil_col, ground_col)
            plane[win] = np.where(hits.on_rim, np.float32(28.0) + 0.2 * ground_col, top)
        np.copyto(shadow[win], sh_soil, where=hits.use_top)
    lit = 1.0 - shadow
    for plane in colour:
        plane *= lit
        plane *= 0.9
    cam_pts = _background_points(calib, cam, u_offset_px, hits.depth) if want_points else None
    return colour, hits.depth, cam_pts


def _background_points(calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float,
                       depth: np.ndarray) -> np.ndarray:
    """The camera-frame points `rays * depth[..., None]`: a ray is (u, v, 1) with u by column and v by
    row, so each product is a row or column broadcast, and the z is the depth itself (1 · d = d)."""
    rays = _camera_rays(calib, cam.rotation, u_offset_px)[0]
    return cv2.merge([rays[0, :, 0][None, :] * depth, rays[:, 0, 1][:, None] * depth, depth])


@dataclass
class _SurfaceLayers:
    """What a render needs of the plant's surface at one sample spacing (one camera height)."""

    pts: SurfacePoints
    shaded: np.ndarray  # (3, N) B, G, R planes after Lambert, canopy and leaf-on-leaf shadow terms
    shadows: tuple[_LazyPlanes, _LazyPlanes]  # ground shadow factors on the soil and ground planes
    furniture: _Furniture | None
    normals_by_rotation: dict[tuple[str, bytes], np.ndarray] = field(default_factory=dict)


class WorldRenderCache:
    """The per-world parts of `render_pair`, kept between renders of the same world.

    Ground textures and sensor noise are the world's own (seeded by it); the surface layers
    depend on the camera's height through the sample spacing, so the last `heights_kept` of them
    are kept; the last rendered pair is kept for a repeat of the same pose. Thread-safe: a render
    holds the cache's lock, so a warm-up and a capture of the same world never both compute.
    About 0.2–0.3 GB per world at 1440×1080 (the textures over the box seen, ~50 MB at the imaging
    height; the surface samples; the noise, 37 MB).
    """

    def __init__(self, world: PlantWorld, *, heights_kept: int = 2) -> None:
        self.world = world
        self.heights_kept = heights_kept
        self.lock = threading.Lock()
        self._textures: _GroundTextures | None = None
        self._noise: dict[tuple[int, int], tuple[tuple[float, float], tuple[np.ndarray, np.ndarray]]] = {}
        self._layers: OrderedDict[tuple[float, float], _SurfaceLayers] = OrderedDict()
        self._last: tuple[tuple[object, ...], RenderedPair] | None = None

    def offer(self, calib: StereoCalibration, camera: CameraExtrinsics, pair: RenderedPair) -> None:
        """Keep `pair`, rendered elsewhere of this same world from `camera` (a read-ahead in another
        process: the world is deterministic in its seed), as the last pair; a repeat of that pose
        then returns it."""
        pair.set_read_only()
        with self.lock:
            self._last = (_pose_key(calib, camera), pair)

    def has_pose(self, calib: StereoCalibration, camera: CameraExtrinsics) -> bool:
        """Whether the last pair kept is the one from `camera` (a read-ahead need not render it)."""
        with self.lock:
            return self._last is not None and self._last[0] == _pose_key(calib, camera)

    def textures(self) -> _GroundTextures:
        if self._textures is None:
            self._textures = _ground_textures(self.world)
        return self._textures

    def noise(self, h: int, w: int) -> tuple[tuple[float, float], tuple[np.ndarray, np.ndarray]]:
        """Per camera: the sensor gain and the noise field, drawn in the order a render always drew them."""
        hit = self._noise.get((h, w))
        if hit is None:
            world = self.world
            rng = np.random.default_rng(world.seed ^ 0xC0FFEE)
            left = _normal_f32(rng, world.noise_sigma, (h, w, 3))
            gain_right = world.gain * float(rng.uniform(0.98, 1.02))
            right = _normal_f32(rng, world.noise_sigma, (h, w, 3))
            hit = ((world.gain * 1.0, gain_right), (left, right))
            self._noise[(h, w)] = hit
        return hit

    def normals_in(self, rotation: np.ndarray, surface: _SurfaceLayers) -> np.ndarray:
        """The surface's normals in a camera of this rotation, (N, 3): kept per rotation, which a
        gantry's wrist repeats."""
        key = (rotation.dtype.str, rotation.tobytes())
        hit = surface.normals_by_rotation.get(key)
        if hit is None:
            hit = surface.pts.normal @ rotation
            surface.normals_by_rotation.clear()  # one wrist pose at a time is the common case
            surface.normals_by_rotation[key] = hit
        return hit

    def surface(self, cam: CameraExtrinsics, fx: float) -> _SurfaceLayers:
        key = (float(cam.centre_m[2]), float(fx))  # all that world_points reads of the camera
        hit = self._layers.get(key)
        if hit is not None:
            self._layers.move_to_end(key)
            return hit
        world = self.world
        pts = world_points(world, cam, fx)
        light = np.asarray(world.light_dir, np.float32)
        stem_top = world.tubes[0].end_m[2]  # tube 0 is the main stem
        lambert = 0.45 + 0.65 * np.abs(pts.normal @ light)
        canopy = 0.72 + 0.28 * np.clip(pts.xyz[:, 2] / max(stem_top, 1e-3), 0, 1)
        # B, G, R planes (3, N): the same products as colour * factor[:, None], by contiguous rows
        shaded = pts.colour.T * (lambert * canopy)[None, :]
        textures = self.textures()
        shadows = (_shadow_planes(world, pts, 0.0),
                   _shadow_planes(world, pts, -world.pot_height_m if world.floor_z_m is None else world.floor_z_m))
        if world.leaf_shadow_strength > 0:
            shaded *= (1.0 - world.leaf_shadow_strength * _leaf_shadows(world, pts))[None, :]
        furniture = _Furniture(world, pts, textures) if (world.solids or world.pots) else None
        layers = _SurfaceLayers(pts, shaded, shadows, furniture)
        self._layers[key] = layers
        while len(self._layers) > self.heights_kept:
            self._layers.popitem(last=False)
        return layers


def render_pair(world: PlantWorld, calib: StereoCalibration, camera: CameraExtrinsics | None = None, *,
                cache: WorldRenderCache | None = None) -> RenderedPair:
    """Render the rectified pair the calibrated rig sees from `camera` (default: the imaging pose).

    With `cache` (made for this same world) the per-world parts are reused and the pair, the same
    either way, is read-only: a repeat of the cache's last pose returns that same pair, and its
    ground truth beyond depth and labels is formed on first access (`RenderedPair`). Without one,
    every field is formed now (a pair kept long must not keep the render's working arrays)."""
    cam = camera or camera_for_world(world)
    if cache is None:
        pair = _render(world, calib, cam, WorldRenderCache(world))  # the caller's own, writable pair
        pair.arrays()
        return pair
    if cache.world is not world:
        raise ValueError("a WorldRenderCache renders only the world it was made for")
    key = _pose_key(calib, cam)
    with cache.lock:
        if cache._last is not None and cache._last[0] == key:
            return cache._last[1]
        pair = _render(world, calib, cam, cache)
        pair.set_read_only()
        cache._last = (key, pair)
        return pair


def render_seeded(seed: int, difficulty: str, calib: StereoCalibration, rotation: np.ndarray,
                  centre_m: np.ndarray, out_dir: str) -> dict[str, str]:
    """`render_pair` of the world generated from (seed, difficulty), from this camera, written as
    one ``.npy`` per field into `out_dir`: what another process renders for the sim's read-ahead.
    Returns the files by field; `load_pair` maps them back without a copy (a 70 MB pickle would
    hold the receiving process's GIL for a long while)."""
    pair = render_pair(generate_world(seed, difficulty), calib, CameraExtrinsics(rotation, centre_m))
    files = {}
    for name, array in pair.arrays().items():
        path = os.path.join(out_dir, f"{name}.npy")
        np.save(path, array)
        files[name] = path
    return files


def load_pair(files: dict[str, str]) -> RenderedPair:
    """The pair `render_seeded` wrote, memory-mapped read-only; the files are unlinked (the mapping
    keeps the pages)."""
    arrays = {name: np.load(path, mmap_mode="r") for name, path in files.items()}
    for path in files.values():
        with contextlib.suppress(OSError):
            os.unlink(path)
    return RenderedPair(**arrays)


def _pose_key(calib: StereoCalibration, cam: CameraExtrinsics) -> tuple[object, ...]:
    return calib, cam.rotation.dtype.str, cam.rotation.tobytes(), cam.centre_m.dtype.str, cam.centre_m.tobytes()


def _render(world: PlantWorld, calib: StereoCalibration, cam: CameraExtrinsics, cache: WorldRenderCache) -> RenderedPair:
    """Both cameras' images and the left camera's ground truth.

    Pixels are addressed by their flat index: a foreground pixel takes its winning point's value and
    every other pixel keeps the background's (the selection np.where would make, without a
    whole-image pass per field), and images are composed one colour plane at a time (per pixel and
    channel the same float32 operations as on the BGR image; lens blur is per channel too)."""
    surface = cache.surface(cam, calib.fx)
    pts, shaded, shadows, furniture = surface.pts, surface.shaded, surface.shadows, surface.furniture
    textures = cache.textures()
    cam_xyz = cam.to_camera(pts.xyz)
    h, w = calib.height, calib.width
    sides = ((0.0, 0.0), (calib.baseline_m, calib.doffs_px))
    bufs = _splat_pair(cam_xyz, calib, sides)
    hits = [_ground_hits(world, calib, cam, u_off, shift_m) for shift_m, u_off in sides]
    _cover_background(hits, textures, shadows)
    gains, noise = cache.noise(h, w)
    temp = np.asarray(world.colour_temperature_bgr, np.float32)
    out: list[np.ndarray] = []
    gt: dict[str, np.ndarray] = {}
    later = None
    for side, ((shift_m, u_off), buf, side_hits) in enumerate(zip(sides, bufs, hits, strict=True)):
        left = side == 0  # the ground truth is the left camera's: the right one needs its colours only
        # The left camera's background points are formed with its late ground truth, except that the
        # furniture replaces some of them.
        bg_col, bg_depth, bg_pts = _background(calib, cam, u_off, side_hits, textures, shadows,
                                               want_points=left and furniture is not None)
        bg_normal = None
        if furniture is not None:
            bgr, bg_depth, bg_pts, bg_normal = furniture.cast(calib, cam, u_off, shift_m, cv2.merge(bg_col), bg_depth,
                                                              bg_pts)
            bg_col = list(cv2.split(bgr))
        has = np.flatnonzero(buf != _EMPTY)
        keys = buf[has]
        near = (keys >> _INDEX_BITS) * _DEPTH_QUANTUM_M < bg_depth.reshape(-1)[has]
        fg = has[near]  # flat indices of the pixels a plant point wins, ascending (row-major)
        won = keys[near] & _INDEX_MASK
        spec = None
        if world.specular_strength > 0:
            spec = _specular(world, pts, won, cam.centre_m + cam.rotation[:, 0] * shift_m)
        planes = []
        for c, plane in enumerate(bg_col):
            value = np.take(shaded[c], won)
            _flat(plane)[fg] = value if spec is None else value + spec
            # Lens blur, then sensor: gain, white balance, shot-like noise; the right sensor differs slightly.
            img = cv2.GaussianBlur(plane, (0, 0), world.blur_sigma_px)
            np.multiply(img, gains[side], out=img)
            img *= temp[c]
            planes.append(img)
        img = cv2.merge(planes)
        img += noise[side]
        np.clip(img, 0, 255, out=img)
        out.append(img.astype(np.uint8))
        if left:
            depth = bg_depth.astype(np.float32, copy=True)
            _flat(depth)[fg] = np.take(cam_xyz[:, 2], won)
            instance = np.take(pts.instance, won).astype(np.uint16)
            labels = np.zeros((h, w), np.uint16)
            _flat(labels)[fg] = instance
            later = functools.partial(_late_truth, calib, cam, cache, surface, cam_xyz, fg, won, instance,
                                      bg_depth, bg_pts, bg_normal)
            gt.update(depth=depth, labels=labels)
    return RenderedPair(out[0], out[1], gt["depth"], gt["labels"], later=later)


def _late_truth(calib: StereoCalibration, cam: CameraExtrinsics, cache: WorldRenderCache, surface: _SurfaceLayers,
                cam_xyz: np.ndarray, fg: np.ndarray, won: np.ndarray, instance: np.ndarray, bg_depth: np.ndarray,
                bg_pts: np.ndarray | None, bg_normal: np.ndarray | None) -> dict[str, np.ndarray]:
    """The left camera's ground truth beyond depth and labels (`RenderedPair`'s late fields).

    `fg`/`won`: the flat indices of the pixels a plant point wins and those points; `bg_*`: the
    background's depth, camera points (None: formed here from the depth) and normals (None: -z)."""
    h, w = calib.height, calib.width
    pts = surface.pts
    stem = np.zeros((h, w), bool)
    _flat(stem)[fg] = np.take(pts.kind, won) == KIND_STEM
    with cache.lock:  # formed late, possibly while another render of this world runs
        n_cam = cache.normals_in(cam.rotation, surface)
    n_won = np.take(n_cam, won, axis=0)
    n_won = np.where((n_won[..., 2:3] > 0), -n_won, n_won)  # face the camera
    if bg_normal is None:
        normals = np.zeros((h, w, 3), np.float32)
        normals[..., 2] = -1.0
    else:
        normals = bg_normal.astype(np.float32, copy=False)  # the furniture's own array
    _flat(normals, 3)[fg] = n_won
    on_leaf = instance > 0
    leaf_px, leaf_won = fg[on_leaf], won[on_leaf]
    edge = np.full((h, w), np.nan, np.float32)
    _flat(edge)[leaf_px] = np.take(pts.edge_mm, leaf_won)
    midrib = np.full((h, w), np.nan, np.float32)
    _flat(midrib)[leaf_px] = np.take(pts.midrib_mm, leaf_won)
    points = _background_points(calib, cam, 0.0, bg_depth) if bg_pts is None else bg_pts.astype(np.float32, copy=False)
    _flat(points, 3)[fg] = np.take(cam_xyz, won, axis=0)
    return {"stem_mask": stem, "normals": normals, "edge_mm": edge, "midrib_mm": midrib, "points_cam_m": points}


def _flat(image: np.ndarray, channels: int = 0) -> np.ndarray:
    """A flat view of a C-contiguous image, (H·W,) or (H·W, channels): writing into it writes the image."""
    if not image.flags.c_contiguous:
        raise ValueError("a flat view needs a C-contiguous image")
    return image.reshape(-1, channels) if channels else image.reshape(-1)


# ---- the wider levels: grounds, furniture, leaf shadows, highlights ------------------------------


def _wood_ground(rng: np.random.Generator, soil: np.ndarray) -> np.ndarray:
    """Wooden planks along world x: 8–15 cm boards with grain and dark seams."""
    coords = (np.arange(_GROUND_RES, dtype=np.float32) / _GROUND_RES) * _GROUND_EXTENT_M
    plank_m = float(rng.uniform(0.08, 0.15))
    board = np.floor(coords / plank_m).astype(np.int64)
    tone = rng.uniform(0.8, 1.15, board.max() + 1).astype(np.float32)[board]  # per board (rows)
    warp = _noise_texture(rng, _GROUND_RES, ((8, 0.02), (32, 0.006)))
    grain = np.sin((coords[:, None] + warp) * 2 * np.pi / float(rng.uniform(0.003, 0.006)))
    base = np.asarray((70.0, 118.0, 165.0), np.float32) * float(rng.uniform(0.75, 1.1))
    wood = base[None, None, :] * (tone[:, None, None] * (0.88 + 0.12 * grain[..., None]))
    wood += _noise_texture(rng, _GROUND_RES, ((256, 5.0), (1024, 7.0)))[..., None]
    seam = np.abs(((coords / plank_m) % 1.0) - 0.5) > 0.49
    wood[seam] *= 0.35
    return wood


def _tray_ground(rng: np.random.Generator, soil: np.ndarray) -> np.ndarray:
    """The soil in a seedling tray's cells (their walls are solids of the world)."""
    return soil * 0.8 + _noise_texture(rng, _GROUND_RES, ((512, 6.0),))[..., None]


def _floor_ground(rng: np.random.Generator, soil: np.ndarray) -> np.ndarray:
    """A concrete floor (seen beyond a bench's edge)."""
    floor = np.full_like(soil, 88.0) + _noise_texture(rng, _GROUND_RES, ((64, 10.0), (512, 9.0), (1024, 8.0)))[..., None]
    return floor * np.asarray((0.95, 1.0, 1.02), np.float32)


def _soil_ground(rng: np.random.Generator, soil: np.ndarray) -> np.ndarray:
    return soil * 0.85 + _noise_texture(rng, _GROUND_RES, ((128, 8.0), (1024, 10.0)))[..., None]


_WIDE_GROUNDS = {"wood": _wood_ground, "seedling_tray": _tray_ground, "bench": _floor_ground, "soil_bed": _soil_ground}


def _mesh_texture(seed: int) -> np.ndarray:
    """A galvanised expanded-metal bench top over the world-XY texture grid (BGR float32)."""
    rng = np.random.default_rng(seed)
    coords = (np.arange(_GROUND_RES, dtype=np.float32) / _GROUND_RES) * _GROUND_EXTENT_M
    pitch = float(rng.uniform(0.012, 0.02))
    a = (coords[None, :] + coords[:, None]) / pitch
    b = (coords[None, :] - coords[:, None]) / pitch
    strand = (np.abs((a % 1.0) - 0.5) > 0.38) | (np.abs((b % 1.0) - 0.5) > 0.38)
    metal = np.where(strand, np.float32(150.0), np.float32(45.0))
    metal = metal + _noise_texture(rng, _GROUND_RES, ((256, 6.0), (1024, 8.0)))
    return np.repeat(metal[..., None], 3, axis=2) * np.asarray((1.02, 1.0, 0.97), np.float32)


def _world_uv(pw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scale = _GROUND_RES / _GROUND_EXTENT_M
    return (((pw[..., 0] + _GROUND_EXTENT_M / 2) * scale).astype(np.float32),
            ((pw[..., 1] + _GROUND_EXTENT_M / 2) * scale).astype(np.float32))


def _sample(tex: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int = cv2.BORDER_REFLECT) -> np.ndarray:
    """Bilinear texture look-up at float pixel coordinates (2-D maps, as for an image window)."""
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=border)


class _Furniture:
    """Pots (walls, neighbours' soil and rims) and solid boxes, ray-cast into the background.

    Each object is cast only inside the image box its corners project to, so thin tray walls and
    small labels cost little.
    """

    def __init__(self, world: PlantWorld, pts: SurfacePoints, textures: _GroundTextures) -> None:
        self.world = world
        self.light = np.asarray(world.light_dir, np.float32)
        textures.cover_all()  # the neighbours' pots sample the soil texture anywhere
        self.soil_tex = textures.soil
        ground_z = -world.pot_height_m
        rng = np.random.default_rng(world.seed ^ 0xF0_7E)
        # (centre x, y, outer radius, bottom z, top z, soil radius, BGR)
        self.pots = [(0.0, 0.0, world.pot_radius_m, ground_z, 0.0, (28.0, 28.0, 30.0))]
        for pot in world.pots:
            colour = (30.0, 30.0, 33.0) if rng.random() < 0.6 else (62.0, 98.0, 168.0)  # black or terracotta
            self.pots.append((pot.centre_m[0], pot.centre_m[1], pot.radius_m, pot.centre_m[2] - pot.height_m,
                              pot.centre_m[2], colour))
        self.pot_shadows = {pot.centre_m[2]: _shadow_map(world, pts, pot.centre_m[2]) for pot in world.pots}
        self.ground_shadow = _shadow_map(world, pts, ground_z) if world.floor_z_m is not None else None
        self.mesh = _mesh_texture(world.seed ^ 0xBE_4C) if any(b.kind == "bench" for b in world.solids) else None
        self.cards = {label.card_index: (label_texture(label, world.solids[label.card_index]), label.paper_bgr)
                      for label in world.labels}

    def cast(
        self, calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float, baseline_x_m: float,
        colour: np.ndarray, depth: np.ndarray, cam_pts: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """Nearer furniture replaces the background's colour, depth and point (when given); returns
        its normals too."""
        h, w = calib.height, calib.width
        colour, depth = colour.copy(), depth.copy()
        cam_pts = None if cam_pts is None else cam_pts.copy()
        normals = np.zeros((h, w, 3), np.float32)
        normals[..., 2] = -1.0
        origin = (cam.centre_m + cam.rotation[:, 0] * baseline_x_m).astype(np.float64)
        rot = cam.rotation.astype(np.float64)
        uu = (np.arange(w, dtype=np.float64) - calib.cx - u_offset_px) / calib.fx
        vv = (np.arange(h, dtype=np.float64) - calib.cy) / calib.fy

        def roi(lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice] | None:
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            return _image_box(corners, origin, rot, calib, u_offset_px, near_m=0.02, margin_px=1)

        def rays(win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
            cam_rays = np.empty((win[0].stop - win[0].start, win[1].stop - win[1].start, 3))
            cam_rays[..., 0], cam_rays[..., 1], cam_rays[..., 2] = uu[None, win[1]], vv[win[0], None], 1.0
            return cam_rays, cam_rays @ rot.T

        def put(win: tuple[slice, slice], hit: np.ndarray, t: np.ndarray, cam_rays: np.ndarray, col: np.ndarray,
                n_world: np.ndarray) -> None:
            if not hit.any():
                return
            n_hit, t_hit = n_world[hit], t[hit]
            shade = 0.55 + 0.45 * np.clip(n_hit @ self.light, 0.0, 1.0)
            sub_c, sub_d, sub_n = colour[win], depth[win], normals[win]
            sub_c[hit] = col[hit] * shade[:, None] * 0.9
            sub_d[hit] = t_hit
            if cam_pts is not None:
                cam_pts[win][hit] = cam_rays[hit] * t_hit[:, None]
            sub_n[hit] = n_hit @ rot

        for pot_index, (cx, cy, radius, bottom, top, pot_bgr) in enumerate(self.pots):
            outer = radius + POT_RIM_WIDTH_M
            win = roi(np.array([cx - outer, cy - outer, bottom]), np.array([cx + outer, cy + outer, top]))
            if win is None:
                continue
            cam_rays, d = rays(win)
            ox, oy = origin[0] - cx, origin[1] - cy
            a = d[..., 0] ** 2 + d[..., 1] ** 2
            b = 2 * (ox * d[..., 0] + oy * d[..., 1])
            disc = b * b - 4 * a * (ox * ox + oy * oy - outer * outer)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-12))
            z = origin[2] + t * d[..., 2]
            wall = (disc > 0) & (t > 0) & (z >= bottom) & (z <= top) & (t < depth[win])
            n_world = np.stack([(ox + t * d[..., 0]) / outer, (oy + t * d[..., 1]) / outer, np.zeros_like(t)], -1)
            put(win, wall, t, cam_rays, np.broadcast_to(np.asarray(pot_bgr), d.shape), n_world)
            if pot_index == 0:
                continue  # the target pot's soil and rim are the background's (as on the original levels)
            t = (top - origin[2]) / np.where(np.abs(d[..., 2]) > 1e-9, d[..., 2], -1e-9)
            p = origin + d * t[..., None]
            r = np.hypot(p[..., 0] - cx, p[..., 1] - cy)
            disc_hit = (r <= outer) & (t > 0) & (t < depth[win])
            mx, my = _world_uv(p)
            soil = _sample_planes(self.soil_tex, mx, my)
            shadow = _sample(self.pot_shadows[top], mx, my, cv2.BORDER_CONSTANT)
            col = np.where((r <= radius)[..., None], soil * (1.0 - shadow[..., None]), np.asarray(pot_bgr) * 1.1)
            up = np.zeros_like(d)
            up[..., 2] = 1.0
            # Soil is shaded like the ground (shadows, no Lambert term): undo put's shading for it.
            put(win, disc_hit, t, cam_rays, col / (0.55 + 0.45 * max(float(self.light[2]), 0.0)), up)
        for index, box in enumerate(self.world.solids):
            lo, hi = np.asarray(box.min_m, np.float64), np.asarray(box.max_m, np.float64)
            win = roi(lo, hi)
            if win is None:
                continue
            cam_rays, d = rays(win)
            safe = np.where(np.abs(d) > 1e-12, d, 1e-12)
            t1, t2 = (lo - origin) / safe, (hi - origin) / safe
            t_lo, t_hi = np.minimum(t1, t2), np.maximum(t1, t2)
            t_near, t_far = t_lo.max(axis=-1), t_hi.min(axis=-1)
            hit = (t_near <= t_far) & (t_near > 1e-4) & (t_near < depth[win])
            if not hit.any():
                continue
            axis = t_lo.argmax(axis=-1)
            n_world = np.zeros_like(d)
            np.put_along_axis(n_world, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
            p = origin + d * t_near[..., None]
            top_face = axis == 2
            col = self._box_colour(index, box.kind, p, top_face)
            put(win, hit, t_near, cam_rays, col, n_world)
        return colour, depth, cam_pts, normals

    def _box_colour(self, index: int, kind: str, p: np.ndarray, top_face: np.ndarray) -> np.ndarray:
        """Albedo of a box's visible points: printed card tops, mesh bench tops, black tray plastic."""
        col = np.empty(p.shape, np.float64)
        if kind == "label":
            card = self.world.solids[index]
            tex, paper = self.cards.get(index, (None, (225.0, 230.0, 230.0)))
            col[:] = paper
            if tex is not None:
                mx = ((p[..., 0] - card.min_m[0]) / (card.max_m[0] - card.min_m[0]) * (tex.shape[1] - 1)).astype(np.float32)
                # Image rows run along -y (the camera looks down), so the print's rows do too: it reads upright.
                my = ((card.max_m[1] - p[..., 1]) / (card.max_m[1] - card.min_m[1]) * (tex.shape[0] - 1)).astype(np.float32)
                col = np.where(top_face[..., None], _sample(tex, mx, my, cv2.BORDER_REPLICATE), col)
        elif kind == "bench" and self.mesh is not None:
            col[:] = (120.0, 122.0, 125.0)
            mx, my = _world_uv(p)
            top = _sample(self.mesh, mx, my)
            if self.ground_shadow is not None:
                top = top * (1.0 - _sample(self.ground_shadow, mx, my, cv2.BORDER_CONSTANT)[..., None])
            col = np.where(top_face[..., None], top, col)
        else:  # black tray plastic, a little lighter on the worn rim tops
            col[:] = (32.0, 32.0, 36.0)
            col[top_face] = (44.0, 44.0, 48.0)
        return col


def _leaf_shadows(world: PlantWorld, pts: SurfacePoints, cell_m: float = 0.0015) -> np.ndarray:
    """Per point 1 where another part of the plant lies between it and the light (a shadow map).

    Points are binned across the light direction; each bin keeps the point nearest the light. The
    tolerance grows with the surface's slope to the light so a leaf does not shadow itself.
    """
    light = np.asarray(world.light_dir, np.float64)
    a = np.cross(light, [1.0, 0.0, 0.0] if abs(light[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(light, a)
    xyz = pts.xyz.astype(np.float64)
    pa, pb, toward = xyz @ a, xyz @ b, xyz @ light
    ia = ((pa - pa.min()) / cell_m).astype(np.int64)
    ib = ((pb - pb.min()) / cell_m).astype(np.int64)
    n_a, n_b = int(ia.max()) + 1, int(ib.max()) + 1
    flat = ib * n_a + ia
    nearest = np.full(n_a * n_b, -np.inf)
    np.maximum.at(nearest, flat, toward)
    grid = cv2.dilate(nearest.reshape(n_b, n_a).astype(np.float32), np.ones((3, 3), np.uint8)).ravel()
    cos = np.abs(pts.normal.astype(np.float64) @ light)
    tolerance = 0.003 + 2.5 * cell_m * np.sqrt(1.0 - np.minimum(cos, 1.0) ** 2) / np.maximum(cos, 0.2)
    return (grid[flat] > toward + tolerance).astype(np.float32)


def _specular(world: PlantWorld, pts: SurfacePoints, won: np.ndarray, eye_m: np.ndarray) -> np.ndarray:
    """Blinn-Phong highlight of the visible points `won` as seen from `eye_m`, one value for all three
    channels (view dependent, so the two cameras see it at different places, as on a waxy real leaf)."""
    idx = won
    xyz, normal = pts.xyz[idx], pts.normal[idx]
    view = eye_m[None, :] - xyz
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    facing = np.sign(np.einsum("ij,ij->i", normal, view))[:, None]
    normal = normal * facing
    light = np.asarray(world.light_dir, np.float32)
    half = view + light[None, :]
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    lit = (normal @ light) > 0
    strength = np.where(lit & (pts.kind[idx] == KIND_LEAF),
                        np.clip(np.einsum("ij,ij->i", normal, half), 0.0, 1.0) ** world.specular_exponent, 0.0)
    return (255.0 * world.specular_strength * strength).astype(np.float32, copy=False)
