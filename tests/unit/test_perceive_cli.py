"""`leafgrasp perceive` and `leafgrasp sim scenes` per CONTRACTS.md: outputs, batches, exit codes, messages."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli import main
from services.sim.scenes import GeneratedScene, write_scene_folder
from shared.images import write_png
from shared.scene_folders import scene_dirs
from tests.conftest import SMALL_CALIBRATION

LEAFGRASP = Path(sys.executable).with_name("leafgrasp")


def run(argv: Sequence[object], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run the CLI in this process: (exit status, stdout, stderr); argparse's SystemExit counts as a status."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def scene_root(small_scenes: list[GeneratedScene], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scene folders of two small scenes, written once for this module."""
    root = tmp_path_factory.mktemp("scenes")
    for scene in small_scenes[:2]:
        write_scene_folder(scene, root)
    return root


@pytest.fixture(scope="module")
def pair(scene_root: Path) -> tuple[Path, Path, Path]:
    folder = scene_dirs(scene_root)[0]
    return folder / "left.png", folder / "right.png", folder / "calib.json"


def _calib(tmp_path: Path, changes: dict[str, object] | None = None) -> Path:
    """SMALL_CALIBRATION as a file, with fields changed (None: removed)."""
    data: dict[str, object] = SMALL_CALIBRATION.model_dump()
    for key, value in (changes or {}).items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(data))
    return path


def check_outputs(out: Path, shape: tuple[int, int]) -> dict[str, object]:
    """The perceive outputs of one scene: depth.npy, labels.png and scene.json agree with each other."""
    depth = np.load(out / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == shape
    assert not np.isinf(depth).any() and (depth[np.isfinite(depth)] > 0).all()  # NaN, not 0 or inf, is unknown
    labels = cv2.imread(str(out / "labels.png"), cv2.IMREAD_UNCHANGED)
    assert labels is not None and labels.dtype == np.uint16 and labels.shape == shape
    info = json.loads((out / "scene.json").read_text())
    ids = {leaf["id"] for leaf in info["leaves"]}
    assert {int(i) for i in np.unique(labels) if i} == ids
    for leaf in info["leaves"]:
        assert (labels == leaf["id"]).sum() == leaf["pixels"]  # full-resolution pixels
        assert {"centroid_m", "area_cm2", "normal", "plane_residual_mm", "occlusion_ratio",
                "touches_border"} <= set(leaf)
    assert {"depth", "segmentation", "fusion", "total"} <= set(info["timing_ms"])
    if (out / "depth_filled.png").exists():  # --fill-depth: which depths are predicted, not measured
        filled = cv2.imread(str(out / "depth_filled.png"), cv2.IMREAD_UNCHANGED)
        assert filled is not None and filled.dtype == np.uint8 and filled.shape == shape
        assert np.isfinite(depth[filled > 0]).all() and (labels[filled > 0] > 0).all()
    return info


def test_perceive_single_pair_writes_the_contract_outputs(pair, small_scenes, tmp_path, capsys):
    left, right, calib = pair
    code, out, err = run(["perceive", left, right, "--calib", calib, "--out", tmp_path / "out", "--fill-depth"], capsys)
    assert code == 0, err
    shape = (SMALL_CALIBRATION.height, SMALL_CALIBRATION.width)
    assert (tmp_path / "out" / "depth_filled.png").exists()
    info = check_outputs(tmp_path / "out", shape)
    leaves = info["leaves"]
    assert isinstance(leaves, list) and len(leaves) >= 3
    assert f"{len(leaves)} leaves" in out  # the leaf table
    depth = np.load(tmp_path / "out" / "depth.npy")
    assert np.isnan(depth).any()  # occlusions stay unknown, not filled
    gt = small_scenes[0].pair.depth_m
    known = np.isfinite(depth) & (small_scenes[0].pair.labels > 0)
    assert np.median(np.abs(depth[known] - gt[known])) < 0.005


def test_perceive_batch_keeps_going_past_bad_scenes(scene_root, tmp_path, capsys):
    root = tmp_path / "scenes"
    good = scene_dirs(scene_root)
    # Name order interleaves good and bad scenes.
    names = {"a_good": good[0], "b_truncated": good[0], "c_good": good[1], "d_no_fx": good[1]}
    for name, source in names.items():
        (root / name).mkdir(parents=True)
        for f in ("left.png", "right.png", "calib.json"):
            (root / name / f).write_bytes((source / f).read_bytes())
    data = (root / "b_truncated" / "left.png").read_bytes()
    (root / "b_truncated" / "left.png").write_bytes(data[: len(data) // 2])
    calib = json.loads((root / "d_no_fx" / "calib.json").read_text())
    del calib["fx"]
    (root / "d_no_fx" / "calib.json").write_text(json.dumps(calib))
    (root / "not_a_scene").mkdir()  # no pair inside: not a scene at all
    code, out, err = run(["perceive", "--scenes", root, "--out", tmp_path / "out"], capsys)
    assert code == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert [line["scene"] for line in lines] == sorted(names)
    assert [line["status"] for line in lines] == ["ok", "error", "ok", "error"]
    assert "left.png" in lines[1]["error"] and "truncated" in lines[1]["error"]
    assert "fx" in lines[3]["error"]
    for line in (lines[0], lines[2]):
        assert line["leaves"] > 0 and line["timing_ms"]["total"] > 0
        check_outputs(tmp_path / "out" / line["scene"], (SMALL_CALIBRATION.height, SMALL_CALIBRATION.width))
    assert not (tmp_path / "out" / "b_truncated").exists()
    assert "2 errors" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["perceive", "--out", "OUT"], "give LEFT RIGHT"),
        (["perceive", "LEFT", "--out", "OUT"], "give LEFT RIGHT"),
        (["perceive", "LEFT", "RIGHT", "--calib", "CALIB"], "--out"),
        (["perceive", "--scenes", "MISSING", "--out", "OUT"], "is not a folder"),
        (["perceive", "LEFT", "RIGHT", "--calib", "CALIB", "--out", "OUT", "--depth", "magic"], "--depth"),
        (["perceive", "LEFT", "RIGHT", "--calib", "CALIB", "--out", "OUT", "--bogus"], "--bogus"),
        (["sim", "scenes", "--n", "0", "--out", "OUT"], "--n"),
        (["sim", "scenes", "--n", "two", "--out", "OUT"], "--n"),
        (["teleport"], "teleport"),
        ([], "command"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(argv, message, pair, tmp_path, capsys):
    left, right, calib = pair
    paths = {"LEFT": left, "RIGHT": right, "CALIB": calib, "OUT": tmp_path / "out", "MISSING": tmp_path / "none"}
    code, out, err = run([paths.get(a, a) for a in argv], capsys)
    assert code == 2
    assert message in err and "Traceback" not in err
    assert out == ""


def _jpeg(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    return buf.tobytes()


def _inputs(tmp_path: Path, pair: tuple[Path, Path, Path], case: str) -> tuple[Path, Path, Path, str]:
    """(left, right, calib, what the message must name) for one kind of unreadable input."""
    left, right, calib = pair
    image = cv2.imread(str(left))
    assert image is not None
    bad = tmp_path / "bad.png"
    if case == "missing image":
        return tmp_path / "nope.png", right, calib, "nope.png"
    if case == "missing calibration":
        return left, right, tmp_path / "nope.json", "nope.json"
    if case == "garbage bytes":
        bad.write_bytes(b"this is not an image at all" * 50)
        return bad, right, calib, "bad.png"
    if case == "empty file":
        bad.write_bytes(b"")
        return left, bad, calib, "bad.png"
    if case == "truncated PNG":
        data = left.read_bytes()
        bad.write_bytes(data[: int(len(data) * 0.9)])
        return left, bad, calib, "bad.png"
    if case == "truncated JPEG":
        jpg = tmp_path / "bad.jpg"
        data = _jpeg(image)
        jpg.write_bytes(data[: int(len(data) * 0.7)])
        return jpg, right, calib, "bad.jpg"
    if case == "left/right size mismatch":
        write_png(bad, image[:-10])
        return left, bad, calib, "bad.png"
    if case == "image size differs from calibration":
        small_l, small_r = tmp_path / "l.png", tmp_path / "r.png"
        write_png(small_l, image[:480, :640])
        write_png(small_r, image[:480, :640])
        return small_l, small_r, calib, "640x480"
    if case == "calibration not JSON":
        (tmp_path / "calib.json").write_text("{'width': 720,")
        return left, right, tmp_path / "calib.json", "calib.json"
    if case == "calibration not an object":
        (tmp_path / "calib.json").write_text("[720, 540]")
        return left, right, tmp_path / "calib.json", "JSON object"
    field, value = case.split(" ", 1)
    changes: dict[str, object] = {field: None if value == "missing" else json.loads(value)}
    return left, right, _calib(tmp_path, changes), field


@pytest.mark.parametrize(
    "case",
    [
        "missing image",
        "missing calibration",
        "garbage bytes",
        "empty file",
        "truncated PNG",
        "truncated JPEG",
        "left/right size mismatch",
        "image size differs from calibration",
        "calibration not JSON",
        "calibration not an object",
        "fx missing",
        "baseline_m missing",
        "cy missing",
        "width missing",
        "fx 0",
        "fy -650",
        "baseline_m 0",
        "width -720",
        "height 0",
        'fx "fast"',
        "width 720.5",
    ],
)
def test_unreadable_inputs_exit_2_naming_the_culprit(case, pair, tmp_path, capsys):
    left, right, calib, culprit = _inputs(tmp_path, pair, case)
    code, out, err = run(["perceive", left, right, "--calib", calib, "--out", tmp_path / "out"], capsys)
    assert code == 2, err
    assert err.startswith("leafgrasp: error: ") and culprit in err
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("field, literal", [("cx", "NaN"), ("baseline_m", "Infinity"), ("doffs_px", "NaN")])
def test_non_finite_calibration_fields_are_rejected(field, literal, pair, tmp_path, capsys):
    left, right, _ = pair
    text = json.dumps({**SMALL_CALIBRATION.model_dump(), field: 12345.0}).replace("12345.0", literal)
    calib = tmp_path / "calib.json"
    calib.write_text(text)
    code, _, err = run(["perceive", left, right, "--calib", calib, "--out", tmp_path / "out"], capsys)
    assert code == 2 and field in err and "Traceback" not in err


@pytest.mark.parametrize("frame", ["black", "soil"])
def test_empty_frames_give_an_empty_leaf_table(frame, tmp_path, capsys):
    h, w = SMALL_CALIBRATION.height, SMALL_CALIBRATION.width
    images = []
    for k in range(2):
        img = np.zeros((h, w, 3), np.uint8)
        if frame == "soil":
            noise = np.random.default_rng(k).normal(0, 6, (h, w, 3))
            img = (np.array([50.0, 70.0, 100.0]) + noise).clip(0, 255).astype(np.uint8)
        images.append(tmp_path / f"{k}.png")
        write_png(images[-1], img)
    calib = _calib(tmp_path)
    code, out, err = run(["perceive", *images, "--calib", calib, "--out", tmp_path / "out"], capsys)
    assert code == 0, err
    info = check_outputs(tmp_path / "out", (h, w))
    assert info["leaves"] == []
    assert "0 leaves" in out
    if frame == "black":
        assert np.isnan(np.load(tmp_path / "out" / "depth.npy")).mean() > 0.95


def test_sim_scenes_writes_the_scenes_layout(tmp_path, capsys, monkeypatch):
    # Rendered at the small test size to stay fast (full size is test_sim's); the command and layout are the same.
    import services.sim.scenes as scenes

    full_size = scenes.generate_scene
    monkeypatch.setattr(scenes, "generate_scene", lambda seed, difficulty=None: full_size(seed, difficulty,
                                                                                          SMALL_CALIBRATION))
    code, out, err = run(["sim", "scenes", "--n", "2", "--seed", "9004", "--out", tmp_path], capsys)
    assert code == 0, err
    folders = scene_dirs(tmp_path)
    assert [f.name for f in folders] == ["scene_09004", "scene_09005"]
    assert len(out.splitlines()) == 2
    for folder in folders:
        assert {p.name for p in folder.iterdir()} == {"left.png", "right.png", "calib.json", "gt.npz", "world.json"}
        left = cv2.imread(str(folder / "left.png"))
        assert left is not None
        calib = json.loads((folder / "calib.json").read_text())
        assert calib == json.loads(SMALL_CALIBRATION.model_dump_json())
        assert left.shape == (calib["height"], calib["width"], 3)


def test_leafgrasp_executable(pair, tmp_path):
    """The installed console script: a real process, real exit status, outputs on disk."""
    if not LEAFGRASP.exists():
        pytest.skip(f"{LEAFGRASP} is not installed (pip install -e . into the venv)")
    left, right, calib = pair
    done = subprocess.run([str(LEAFGRASP), "perceive", str(left), str(right), "--calib", str(calib),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "leaves;" in done.stdout
    check_outputs(tmp_path / "out", (SMALL_CALIBRATION.height, SMALL_CALIBRATION.width))
    bad = subprocess.run([str(LEAFGRASP), "perceive", str(left), str(right), "--calib", str(tmp_path / "none.json"),
                          "--out", str(tmp_path / "out2")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "none.json" in bad.stderr and "Traceback" not in bad.stderr
