"""Generated stereo scenes with ground truth, and the scene-folder layout of CONTRACTS.md.

A scene folder holds `left.png`, `right.png`, `calib.json` (what `--scenes` reads) plus
`gt.npz` (depth_m, labels, stem_mask, normals, edge_mm, midrib_mm) and `world.json` (what was generated).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.sim.plant import DIFFICULTIES, PlantWorld, generate_world
from services.sim.render import RenderedPair, camera_for_world, render_pair
from shared.calibration import StereoCalibration
from shared.images import write_png
from shared.scene import CameraPose

__all__ = [
    "DEFAULT_CALIBRATION",
    "GeneratedScene",
    "SceneGroundTruth",
    "difficulty_for",
    "generate_scene",
    "write_scene_folder",
    "load_ground_truth",
]

DEFAULT_CALIBRATION = StereoCalibration(
    width=1440, height=1080, fx=1300.0, fy=1300.0, cx=719.5, cy=539.5, baseline_m=0.08
)


@dataclass
class GeneratedScene:
    name: str
    world: PlantWorld
    pair: RenderedPair
    calibration: StereoCalibration

    @property
    def camera_pose(self) -> CameraPose | None:
        """Where the left camera was (world frame, Z up), as a gantry reports it with each pair; None
        where the scene's rig reports no pose (the truth stays `camera_for_world(world)`)."""
        if not self.world.pose_reported:
            return None
        cam = camera_for_world(self.world)
        return CameraPose.from_rotation(cam.rotation.astype(np.float64), cam.centre_m.astype(np.float64))


@dataclass
class SceneGroundTruth:
    depth_m: np.ndarray
    labels: np.ndarray
    stem_mask: np.ndarray
    normals: np.ndarray
    edge_mm: np.ndarray
    midrib_mm: np.ndarray
    calibration: StereoCalibration
    world: dict[str, object]


def difficulty_for(index: int) -> str:
    """Mixed difficulty: easy, medium, hard in turn."""
    return DIFFICULTIES[index % len(DIFFICULTIES)]


def generate_scene(seed: int, difficulty: str | None = None,
                   calibration: StereoCalibration = DEFAULT_CALIBRATION) -> GeneratedScene:
    difficulty = difficulty or difficulty_for(seed)
    world = generate_world(seed, difficulty)
    return GeneratedScene(f"scene_{seed:05d}", world, render_pair(world, calibration), calibration)


def _world_summary(scene: GeneratedScene) -> dict[str, object]:
    cam = camera_for_world(scene.world)
    return {
        "seed": scene.world.seed,
        "difficulty": scene.world.difficulty,
        "background": scene.world.background,
        "camera_rotation": cam.rotation.tolist(),
        "camera_centre_m": cam.centre_m.tolist(),
        "camera_pose_reported": scene.world.pose_reported,
        "leaves": [
            {"id": leaf.instance_id, "shape": leaf.shape, "length_m": leaf.length_m,
             "width_m": 2 * leaf.half_width_m, "compound_parent": leaf.compound_parent, "teeth": leaf.teeth,
             "plant": leaf.plant}
            for leaf in scene.world.leaves
        ],
        "pots": [{"centre_m": list(p.centre_m), "radius_m": p.radius_m, "height_m": p.height_m, "plant": p.plant}
                 for p in scene.world.pots],
        "solids": [{"min_m": list(b.min_m), "max_m": list(b.max_m), "kind": b.kind} for b in scene.world.solids],
        "labels": [{"card_index": label.card_index, "text": label.text} for label in scene.world.labels],
        "nuisances": dict(scene.world.extra),
    }


def write_scene_folder(scene: GeneratedScene, out_dir: Path) -> Path:
    folder = Path(out_dir) / scene.name
    folder.mkdir(parents=True, exist_ok=True)
    write_png(folder / "left.png", scene.pair.left_bgr)
    write_png(folder / "right.png", scene.pair.right_bgr)
    (folder / "calib.json").write_text(scene.calibration.model_dump_json(indent=1))
    np.savez_compressed(
        folder / "gt.npz",
        depth_m=scene.pair.depth_m,
        labels=scene.pair.labels,
        stem_mask=scene.pair.stem_mask,
        normals=scene.pair.normals.astype(np.float16),
        edge_mm=scene.pair.edge_mm.astype(np.float16),
        midrib_mm=scene.pair.midrib_mm.astype(np.float16),
    )
    (folder / "world.json").write_text(json.dumps(_world_summary(scene), indent=1))
    return folder


def load_ground_truth(folder: Path) -> SceneGroundTruth:
    folder = Path(folder)
    with np.load(folder / "gt.npz") as gt:
        arrays = {k: gt[k] for k in gt.files}
    calib = StereoCalibration.model_validate_json((folder / "calib.json").read_text())
    world = json.loads((folder / "world.json").read_text())
    return SceneGroundTruth(
        arrays["depth_m"], arrays["labels"], arrays["stem_mask"], arrays["normals"].astype(np.float32),
        arrays["edge_mm"].astype(np.float32), arrays["midrib_mm"].astype(np.float32), calib, world,
    )
