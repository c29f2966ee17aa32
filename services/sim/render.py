"""Render a rectified stereo pair of a PlantWorld, with per-pixel ground truth, by point splatting.

Leaf and tube surfaces are dense point samples (see `plant.py`); each camera keeps, per pixel,
the nearest point (one `np.minimum.at` over a packed depth|index key). Backgrounds (pot soil,
pot rim, seedling tray or bed soil) are ray-plane intersections with world-space textures, so
both cameras see the same surface and stereo matching behaves as on a real rig. Shading is
Lambertian (view independent, again for stereo consistency); shadows are cast on the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.sim.plant import KIND_STEM, PlantWorld, SurfacePoints, sample_leaf, sample_tube
from shared.calibration import StereoCalibration

__all__ = ["CameraExtrinsics", "RenderedPair", "camera_for_world", "render_pair", "world_points"]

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
        return ((xyz_world - self.centre_m) @ self.rotation).astype(np.float32)


@dataclass
class RenderedPair:
    left_bgr: np.ndarray  # uint8 (H, W, 3)
    right_bgr: np.ndarray
    depth_m: np.ndarray  # float32 (H, W): true depth of the visible surface (background too)
    labels: np.ndarray  # uint16 (H, W): leaf instance of the visible surface, 0 otherwise
    stem_mask: np.ndarray  # bool (H, W): stems, petioles, rachises
    normals: np.ndarray  # float32 (H, W, 3): camera-frame unit normal of the visible surface
    edge_mm: np.ndarray  # float32 (H, W): distance to the visible leaf's true outline (mm), NaN off leaves
    midrib_mm: np.ndarray  # float32 (H, W): distance across the visible leaf to its midrib (mm), NaN off leaves
    points_cam_m: np.ndarray  # float32 (H, W, 3): camera-frame point of the visible surface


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


def _splat(cam_xyz: np.ndarray, calib: StereoCalibration, u_offset_px: float) -> np.ndarray:
    """Per pixel, the packed key (depth | point index) of the nearest point; _EMPTY if none."""
    z = cam_xyz[:, 2]
    ok = z > 0.02
    idx = np.nonzero(ok)[0]
    z = z[ok]
    u = np.rint(calib.fx * cam_xyz[ok, 0] / z + calib.cx + u_offset_px).astype(np.int64)
    v = np.rint(calib.fy * cam_xyz[ok, 1] / z + calib.cy).astype(np.int64)
    inb = (u >= 0) & (u < calib.width) & (v >= 0) & (v < calib.height)
    flat = v[inb] * calib.width + u[inb]
    key = (np.rint(z[inb] / _DEPTH_QUANTUM_M).astype(np.int64) << _INDEX_BITS) | idx[inb]
    buf = np.full(calib.width * calib.height, _EMPTY, np.int64)
    np.minimum.at(buf, flat, key)
    return buf


def _noise_texture(rng: np.random.Generator, size: int, octaves: tuple[tuple[int, float], ...]) -> np.ndarray:
    tex = np.zeros((size, size), np.float32)
    for cells, amp in octaves:
        n = rng.standard_normal((cells, cells)).astype(np.float32)
        tex += amp * cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC)
    return tex


_GROUND_EXTENT_M = 1.0  # textures cover ±0.5 m around the pot
_GROUND_RES = 2048


def _ground_textures(world: PlantWorld) -> tuple[np.ndarray, np.ndarray]:
    """World-XY albedo textures (BGR float32) for the pot soil and for the ground around the pot."""
    rng = np.random.default_rng(world.seed ^ 0x5EED)
    fine = ((16, 14.0), (64, 10.0), (256, 12.0), (1024, 14.0))
    soil = np.empty((_GROUND_RES, _GROUND_RES, 3), np.float32)
    soil[:] = world.soil_colour_bgr
    soil += _noise_texture(rng, _GROUND_RES, fine)[..., None]
    # Perlite specks: small bright blobs that real potting soil is full of.
    specks: np.ndarray = (rng.random((_GROUND_RES // 4, _GROUND_RES // 4)) > 0.985).astype(np.float32)
    specks = cv2.resize(specks, (_GROUND_RES, _GROUND_RES), interpolation=cv2.INTER_LINEAR)
    soil += 150.0 * specks[..., None]
    ground = np.empty_like(soil)
    if world.background == "tray":
        ground[:] = (34.0, 34.0, 38.0)
        coords = (np.arange(_GROUND_RES) / _GROUND_RES) * _GROUND_EXTENT_M
        cell = 0.045
        wall = (np.abs(((coords / cell) % 1.0) - 0.5) > 0.42).astype(np.float32)
        walls = np.maximum(wall[None, :], wall[:, None])
        cell_soil = soil * 0.8
        ground = walls[..., None] * (ground + 12.0) + (1 - walls[..., None]) * cell_soil
        ground += _noise_texture(rng, _GROUND_RES, ((512, 6.0),))[..., None]
    else:
        ground[:] = soil * 0.85
        ground += _noise_texture(rng, _GROUND_RES, ((128, 8.0), (1024, 10.0)))[..., None]
    return np.clip(soil, 0, 255), np.clip(ground, 0, 255)


def _shadow_map(world: PlantWorld, pts: SurfacePoints, plane_z: float) -> np.ndarray:
    """Ground shadow darkening factor in [0, 1] over the world-XY texture grid."""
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
    occ = cv2.GaussianBlur(cv2.dilate(occ, np.ones((3, 3), np.uint8)), (0, 0), 3.0)
    occ = cv2.resize(occ, (_GROUND_RES, _GROUND_RES), interpolation=cv2.INTER_LINEAR)
    return np.clip(occ, 0, 1) * world.shadow_strength


def _background(
    world: PlantWorld, calib: StereoCalibration, cam: CameraExtrinsics, u_offset_px: float, baseline_x_m: float,
    textures: tuple[np.ndarray, np.ndarray], shadows: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel background colour, camera depth and camera-frame point for one camera."""
    h, w = calib.height, calib.width
    uu = (np.arange(w, dtype=np.float32) - calib.cx - u_offset_px) / calib.fx
    vv = (np.arange(h, dtype=np.float32) - calib.cy) / calib.fy
    rays = np.empty((h, w, 3), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2] = uu[None, :], vv[:, None], 1.0
    rays_w = rays @ cam.rotation.T
    origin = cam.centre_m + cam.rotation[:, 0] * baseline_x_m

    def hit(plane_z: float) -> tuple[np.ndarray, np.ndarray]:
        t = (plane_z - origin[2]) / np.where(np.abs(rays_w[..., 2]) > 1e-6, rays_w[..., 2], -1e-6)
        return t, origin + rays_w * t[..., None]

    t_soil, p_soil = hit(0.0)
    r_soil = np.hypot(p_soil[..., 0], p_soil[..., 1])
    t_ground, p_ground = hit(-world.pot_height_m)
    in_pot = r_soil <= world.pot_radius_m
    on_rim = (~in_pot) & (r_soil <= world.pot_radius_m + 0.008)
    use_top = in_pot | on_rim
    t = np.where(use_top, t_soil, t_ground)
    pw = np.where(use_top[..., None], p_soil, p_ground)
    scale = _GROUND_RES / _GROUND_EXTENT_M
    mx = ((pw[..., 0] + _GROUND_EXTENT_M / 2) * scale).astype(np.float32)
    my = ((pw[..., 1] + _GROUND_EXTENT_M / 2) * scale).astype(np.float32)
    soil_col = cv2.remap(textures[0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    ground_col = cv2.remap(textures[1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    sh_soil = cv2.remap(shadows[0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    sh_ground = cv2.remap(shadows[1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    colour = np.where(in_pot[..., None], soil_col, ground_col)
    colour = np.where(on_rim[..., None], np.float32(28.0) + 0.2 * ground_col, colour)
    shadow = np.where(use_top, sh_soil, sh_ground)
    colour = colour * (1.0 - shadow[..., None]) * 0.9
    depth = t.astype(np.float32)  # camera rays have unit z, so the ray parameter is the depth
    cam_pts = rays * depth[..., None]
    return colour.astype(np.float32), depth, cam_pts


def render_pair(world: PlantWorld, calib: StereoCalibration, camera: CameraExtrinsics | None = None) -> RenderedPair:
    """Render the rectified pair the calibrated rig sees from `camera` (default: the imaging pose)."""
    cam = camera or camera_for_world(world)
    pts = world_points(world, cam, calib.fx)
    cam_xyz = cam.to_camera(pts.xyz)
    light = np.asarray(world.light_dir, np.float32)
    stem_top = world.tubes[0].end_m[2]  # tube 0 is the main stem
    lambert = 0.45 + 0.65 * np.abs(pts.normal @ light)
    canopy = 0.72 + 0.28 * np.clip(pts.xyz[:, 2] / max(stem_top, 1e-3), 0, 1)
    shaded = pts.colour * (lambert * canopy)[:, None]
    textures = _ground_textures(world)
    shadows = (_shadow_map(world, pts, 0.0), _shadow_map(world, pts, -world.pot_height_m))
    h, w = calib.height, calib.width
    images: list[np.ndarray] = []
    gt: dict[str, np.ndarray] = {}
    for side, (shift_m, u_off) in enumerate(((0.0, 0.0), (calib.baseline_m, calib.doffs_px))):
        xyz_side = cam_xyz - np.array([shift_m, 0.0, 0.0], np.float32)
        buf = _splat(xyz_side, calib, u_off)
        bg_col, bg_depth, bg_pts = _background(world, calib, cam, u_off, shift_m, textures, shadows)
        has = buf != _EMPTY
        winner = np.where(has, buf & _INDEX_MASK, 0).reshape(h, w)
        pt_depth = np.where(has, (buf >> _INDEX_BITS) * _DEPTH_QUANTUM_M, np.inf).reshape(h, w)
        fg = (pt_depth < bg_depth).astype(bool)
        img = np.where(fg[..., None], shaded[winner], bg_col)
        images.append(img)
        if side == 0:
            gt["depth"] = np.where(fg, cam_xyz[winner, 2], bg_depth).astype(np.float32)
            gt["labels"] = np.where(fg, pts.instance[winner], 0).astype(np.uint16)
            gt["stem"] = fg & (pts.kind[winner] == KIND_STEM)
            n_cam = (pts.normal @ cam.rotation)[winner]
            n_cam = np.where((n_cam[..., 2:3] > 0), -n_cam, n_cam)  # face the camera
            gt["normals"] = np.where(fg[..., None], n_cam, np.array([0, 0, -1], np.float32)).astype(np.float32)
            gt["edge"] = np.where(fg & (gt["labels"] > 0), pts.edge_mm[winner], np.nan).astype(np.float32)
            gt["midrib"] = np.where(fg & (gt["labels"] > 0), pts.midrib_mm[winner], np.nan).astype(np.float32)
            gt["points"] = np.where(fg[..., None], cam_xyz[winner], bg_pts).astype(np.float32)
    rng = np.random.default_rng(world.seed ^ 0xC0FFEE)
    temp = np.asarray(world.colour_temperature_bgr, np.float32)
    out = []
    for side, img in enumerate(images):
        # Lens blur, then sensor: gain, white balance, shot-like noise; the right sensor differs slightly.
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        gain = world.gain * (1.0 if side == 0 else float(rng.uniform(0.98, 1.02)))
        img = img * gain * temp
        img = img + rng.normal(0.0, world.noise_sigma, img.shape).astype(np.float32)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return RenderedPair(out[0], out[1], gt["depth"], gt["labels"], gt["stem"], gt["normals"], gt["edge"], gt["midrib"],
                        gt["points"])
