"""The grasp model slot: verified hot swaps, every kind of rejection, rollback, swaps under plan load."""

from __future__ import annotations

import json
import re
import statistics
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from services.grasp.config import GraspConfig
from services.grasp.model_slot import ModelSlot, ReleaseRejected
from services.grasp.planner import GraspPlanner
from services.grasp.settings import DEFAULT_MODEL_DIR
from services.perception.pipeline import Perception
from services.sim.scenes import GeneratedScene
from shared.errors import Conflict
from shared.messages import ModelRelease
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, sha256_bytes
from shared.patch_spec import canary_batch
from shared.scene import LeafScene
from shared.signing import build_release, generate_keypair, key_id
from shared.wire import encode

DEFAULT_VERSION = json.loads((DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text())["version"]


def tiny_graph(channels: int = 9, gain: float = 4.0, bias: float = -2.0, sigmoid: bool = True) -> bytes:
    """score = sigmoid(gain · mean(patch) + bias): input ``patches`` [N, C, 32, 32] → ``score`` [N, 1]."""
    x = helper.make_tensor_value_info("patches", TensorProto.FLOAT, ["N", channels, 32, 32])
    y = helper.make_tensor_value_info("score", TensorProto.FLOAT, ["N", 1])
    nodes = [
        helper.make_node("ReduceMean", ["patches"], ["m"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Flatten", ["m"], ["f"], axis=1),
        helper.make_node("Mul", ["f", "gain"], ["g"]),
        helper.make_node("Add", ["g", "bias"], ["logit" if sigmoid else "score"]),
    ]
    if sigmoid:
        nodes.append(helper.make_node("Sigmoid", ["logit"], ["score"]))
    inits = [helper.make_tensor("gain", TensorProto.FLOAT, [], [gain]),
             helper.make_tensor("bias", TensorProto.FLOAT, [], [bias])]
    graph = helper.make_graph(nodes, "tiny", [x], [y], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def canary_scores(model: bytes) -> list[float]:
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    (out,) = session.run(["score"], {"patches": canary_batch()})
    return [float(v) for v in np.asarray(out).ravel()]


def write_model(folder: Path, version: str, model: bytes, *, canary: Any = "auto", **manifest: Any) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    raw = json.loads((DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text())
    raw.update(version=version, sha256=sha256_bytes(model), parent=DEFAULT_VERSION)
    raw["canary_scores"] = canary_scores(model) if canary == "auto" else canary
    raw.update(manifest)
    (folder / MODEL_FILENAME).write_bytes(model)
    (folder / MANIFEST_FILENAME).write_text(json.dumps(raw, indent=1))
    return folder


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return generate_keypair(tmp_path_factory.mktemp("keys"))


@pytest.fixture(scope="module")
def releases(tmp_path_factory: pytest.TempPathFactory, keys: tuple[Path, Path]) -> dict[str, tuple[ModelRelease, bytes]]:
    root = tmp_path_factory.mktemp("releases")
    private = keys[0]
    out = {
        # Sequences in the order the hot-swap test offers them (a lower one after a higher is a replay).
        "good": build_release(write_model(root / "good", "graspcnn-good", tiny_graph()), private, sequence=1),
        "good2": build_release(write_model(root / "good2", "graspcnn-good2", tiny_graph(gain=2.0)), private,
                               sequence=3),
        # The shipped model's graph under a new version: a swap of a real-sized model.
        "real": build_release(
            write_model(root / "real", "graspcnn-real", (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes(),
                        canary=json.loads((DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text())["canary_scores"]),
            private, sequence=2,
        ),
        "eight": build_release(write_model(root / "eight", "graspcnn-eight", tiny_graph(channels=8), canary=None),
                               private, sequence=4),
        "drift": build_release(
            write_model(root / "drift", "graspcnn-drift", tiny_graph(), canary=[0.5] * 8), private, sequence=5
        ),
        "range": build_release(
            write_model(root / "range", "graspcnn-range", tiny_graph(sigmoid=False, bias=3.0), canary=None), private,
            sequence=6,
        ),
    }
    return out


@pytest.fixture
def slot(keys: tuple[Path, Path], tmp_path: Path) -> ModelSlot:
    s = ModelSlot(public_key_path=keys[1], num_threads=1, workdir=tmp_path / "incoming")
    s.load_directory(DEFAULT_MODEL_DIR)
    return s


def assert_still_default(slot: ModelSlot) -> None:
    assert slot.version == DEFAULT_VERSION
    slot.cnn.canary()  # type: ignore[union-attr]  # and it still works


def test_good_release_swaps_and_keeps_the_previous(slot: ModelSlot, releases: Any, tmp_path: Path) -> None:
    release, model = releases["good"]
    before = slot.current
    loaded = slot.offer(release, model)
    assert loaded.version == "graspcnn-good" == slot.version
    assert slot.previous_version == DEFAULT_VERSION
    assert before is not None and before.version == DEFAULT_VERSION  # a holder keeps the old one
    assert before.cnn.predict(canary_batch()).shape == (8,)
    info = slot.info()
    assert info.version == "graspcnn-good" and info.source == "release" and info.key_id == release.key_id
    assert info.accepted_total == 1 and info.rejected_total == 0 and info.last_rejected is None
    assert slot.offer(release, model) is slot.current  # the same release again: nothing changes
    assert slot.info().accepted_total == 1
    assert not any((tmp_path / "incoming").iterdir())  # the temp folder is gone


def test_offer_payload_decodes_the_wire_message(slot: ModelSlot, releases: Any) -> None:
    release, model = releases["good"]
    slot.offer_payload(encode(release, arrays={"model": np.frombuffer(model, np.uint8)}))
    assert slot.version == "graspcnn-good"
    with pytest.raises(ReleaseRejected) as err:
        slot.offer_payload(b"garbage")
    assert err.value.reason == "malformed"
    with pytest.raises(ReleaseRejected) as err:
        slot.offer_payload(encode(release))  # no model array
    assert err.value.reason == "malformed"
    assert slot.version == "graspcnn-good"


def tampered(release: ModelRelease, **changes: Any) -> ModelRelease:
    return release.model_copy(update=changes)


@pytest.mark.parametrize(
    ("name", "change", "reason"),
    [
        # One byte of the signed manifest changed (the training seed, whatever the shipped model's is).
        ("good", lambda r, m, k: (tampered(r, manifest_json=re.sub(r'"seed": (\d+)', lambda s: f'"seed": {int(s[1]) + 1}',
                                                                    r.manifest_json, count=1)), m),
         "bad_signature"),
        ("good", lambda r, m, k: (tampered(r, signature_hex="00" * 64), m), "bad_signature"),
        ("good", lambda r, m, k: (tampered(r, key_id="0123456789abcdef"), m), "unknown_key"),
        ("good", lambda r, m, k: (r, m[:-1] + bytes([m[-1] ^ 1])), "sha256_mismatch"),
        # The version is in the signed envelope: changing it breaks the signature.
        ("good", lambda r, m, k: (tampered(r, version="graspcnn-other"), m), "bad_signature"),
        ("good", lambda r, m, k: (tampered(r, sequence=r.sequence + 100), m), "bad_signature"),
        ("eight", lambda r, m, k: (r, m), "bad_model"),
        ("drift", lambda r, m, k: (r, m), "canary_failed"),
        ("range", lambda r, m, k: (r, m), "canary_failed"),
    ],
)
def test_bad_releases_are_rejected_and_the_old_model_keeps_serving(
    slot: ModelSlot, releases: Any, keys: Any, name: str, change: Any, reason: str
) -> None:
    release, model = change(*releases[name], keys)
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(release, model)
    assert err.value.reason == reason
    assert_still_default(slot)
    info = slot.info()
    assert info.rejected_total == 1 and info.accepted_total == 0
    assert info.last_rejected == release.version
    assert info.last_rejection_reason is not None and info.last_rejection_reason.startswith(reason)
    assert info.previous_version is None


def test_wrong_input_shape_names_the_shape(slot: ModelSlot, releases: Any) -> None:
    with pytest.raises(ReleaseRejected, match=r"input shape \['N', 8, 32, 32\]"):
        slot.offer(*releases["eight"])


def test_release_signed_by_another_site_is_refused(slot: ModelSlot, releases: Any, tmp_path: Path) -> None:
    other_private, _ = generate_keypair(tmp_path / "other")
    folder = write_model(tmp_path / "m", "graspcnn-foreign", tiny_graph())
    release, model = build_release(folder, other_private, sequence=1)
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(release, model)
    assert err.value.reason == "unknown_key"
    # Same key id claimed, other key's signature: the signature check catches it.
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(tampered(release, key_id=key_id(slot_key(slot))), model)
    assert err.value.reason == "bad_signature"
    assert_still_default(slot)


def slot_key(slot: ModelSlot) -> Any:
    return slot._public_key  # noqa: SLF001 - the trusted key, to forge its id


def test_no_public_key_refuses_every_release(releases: Any) -> None:
    s = ModelSlot(public_key_path=None)
    s.load_directory(DEFAULT_MODEL_DIR)
    with pytest.raises(ReleaseRejected) as err:
        s.offer(*releases["good"])
    assert err.value.reason == "no_public_key"
    assert s.version == DEFAULT_VERSION


def test_site_key_provisioned_after_start_up(releases: Any, keys: tuple[Path, Path], tmp_path: Path) -> None:
    path = tmp_path / "site.pub.pem"
    s = ModelSlot(public_key_path=path)  # not there yet: no crash, releases refused
    s.load_directory(DEFAULT_MODEL_DIR)
    with pytest.raises(ReleaseRejected) as err:
        s.offer(*releases["good"])
    assert err.value.reason == "no_public_key" and "site.pub.pem" in str(err.value)
    assert s.info().trusted_key_id is None
    path.write_bytes(keys[1].read_bytes())
    assert s.offer(*releases["good"]).version == "graspcnn-good"
    assert s.info().trusted_key_id == key_id(keys[1])


def test_rollback_swaps_back_and_forth(slot: ModelSlot, releases: Any) -> None:
    empty = ModelSlot(public_key_path=None)
    with pytest.raises(Conflict):
        empty.rollback()
    with pytest.raises(Conflict):
        slot.rollback()  # only the start-up model: nothing to go back to
    slot.offer(*releases["good"])
    slot.offer(*releases["good2"])
    assert (slot.version, slot.previous_version) == ("graspcnn-good2", "graspcnn-good")
    assert slot.rollback().version == "graspcnn-good"
    assert slot.previous_version == "graspcnn-good2"
    assert slot.rollback().version == "graspcnn-good2"  # a second rollback undoes the first


# ------------------------------------------------------------------------------------------
# The replay test: sequences, rollback releases, persistence across restarts


def persistent_slot(keys: tuple[Path, Path], state: Path, tmp_path: Path) -> ModelSlot:
    """A slot as the grasp service builds it at start: folder model, then what it persisted."""
    s = ModelSlot(public_key_path=keys[1], num_threads=1, workdir=tmp_path / "incoming", state_dir=state)
    s.load_directory(DEFAULT_MODEL_DIR)
    s.restore()
    return s


def test_replayed_and_older_releases_are_refused_and_counted(
    keys: tuple[Path, Path], releases: Any, tmp_path: Path
) -> None:
    state = tmp_path / "state"
    slot = persistent_slot(keys, state, tmp_path)
    slot.offer(*releases["good"])  # sequence 1
    slot.offer(*releases["good2"])  # sequence 3
    # The downgrade the probe found: the older signed release offered again.
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(*releases["good"])
    assert err.value.reason == "replayed" and "sequence 1 is not above 3" in str(err.value)
    # A release with a sequence between (signed, never served here) is older too.
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(*releases["real"])  # sequence 2
    assert err.value.reason == "replayed"
    # A forged sequence on a genuine release breaks its signature: no way to dress a replay up.
    old, model = releases["good"]
    with pytest.raises(ReleaseRejected) as err:
        slot.offer(tampered(old, sequence=99), model)
    assert err.value.reason == "bad_signature"
    assert slot.version == "graspcnn-good2"
    info = slot.info()
    assert (info.sequence, info.highest_sequence, info.replays_rejected, info.rejected_total) == (3, 3, 2, 3)
    # The same release again (published, then answered on …/latest) is not a replay.
    assert slot.offer(*releases["good2"]) is slot.current and slot.info().replays_rejected == 2


def test_a_rollback_is_a_new_release_pointing_at_older_weights(
    keys: tuple[Path, Path], releases: Any, tmp_path: Path
) -> None:
    slot = persistent_slot(keys, tmp_path / "state", tmp_path)
    slot.offer(*releases["good"])
    slot.offer(*releases["good2"])
    # The trainer rolls back: the champion before, signed again with the next sequence.
    folder = tmp_path / "rollback"
    folder.mkdir()
    (folder / MODEL_FILENAME).write_bytes(releases["good"][1])
    (folder / MANIFEST_FILENAME).write_text(releases["good"][0].manifest_json)
    again = build_release(folder, keys[0], sequence=4)
    assert slot.offer(*again).version == "graspcnn-good" and slot.info().sequence == 4


def test_the_served_release_and_the_highest_sequence_survive_a_restart(
    keys: tuple[Path, Path], releases: Any, tmp_path: Path
) -> None:
    state = tmp_path / "state"
    first = persistent_slot(keys, state, tmp_path)
    first.offer(*releases["good"])
    first.offer(*releases["good2"])
    assert sorted(p.name for p in state.iterdir()) == ["highest_sequence.json", "model.onnx", "release.json"]

    restarted = persistent_slot(keys, state, tmp_path)
    assert restarted.version == "graspcnn-good2" and restarted.current is not None
    assert restarted.current.source == "release" and restarted.previous_version == DEFAULT_VERSION
    assert restarted.info().highest_sequence == 3
    with pytest.raises(ReleaseRejected) as err:  # the restart forgot nothing
        restarted.offer(*releases["good"])
    assert err.value.reason == "replayed"

    # A local rollback to the folder model persists too; the highest sequence stays.
    restarted.rollback()
    again = persistent_slot(keys, state, tmp_path)
    assert again.version == DEFAULT_VERSION and again.info().highest_sequence == 3

    # Weights altered on disk: the restored release no longer verifies, the folder model serves.
    first_again = persistent_slot(keys, tmp_path / "state2", tmp_path)
    first_again.offer(*releases["good2"])
    model = tmp_path / "state2" / MODEL_FILENAME
    model.write_bytes(model.read_bytes()[:-1] + b"\x00")
    tampered_restart = persistent_slot(keys, tmp_path / "state2", tmp_path)
    assert tampered_restart.version == DEFAULT_VERSION and tampered_restart.info().highest_sequence == 3


# ------------------------------------------------------------------------------------------
# Hot swap under a steady plan load


@pytest.fixture(scope="module")
def scene(small_scenes: list[GeneratedScene]) -> LeafScene:
    g = small_scenes[0]
    return Perception().perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration, scene_id=g.name)


# Late: 25× the median plan of the same run (~10 ms at half resolution on a quiet machine, 100 ms with
# a benchmark beside it). A budget from the machine at hand, not a constant: the swap must never make
# a plan wait, however fast or busy the machine is.
LATE_FACTOR = 25.0


def test_swaps_under_plan_load_drop_and_delay_no_plan(slot: ModelSlot, releases: Any, scene: LeafScene) -> None:
    config = GraspConfig()
    stop = threading.Event()
    lock = threading.Lock()
    timings: list[float] = []
    versions: list[str | None] = []
    failures: list[str] = []
    started = threading.Barrier(3)

    def planner_loop() -> None:
        started.wait()
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                loaded = slot.current  # one read per plan: the plan keeps this model
                result = GraspPlanner(config, loaded.cnn if loaded else None).plan(scene)
                ok = result.plan.status == "ok" and result.plan.model_version == (loaded.version if loaded else None)
                if not ok:
                    failures.append(f"{result.plan.status}: {result.plan.error or result.plan.reason}")
            except Exception as exc:  # noqa: BLE001 - counted as a failed plan
                failures.append(repr(exc))
            dt = time.perf_counter() - t0
            with lock:
                timings.append(dt)
                versions.append(result.plan.model_version)

    threads = [threading.Thread(target=planner_loop, name=f"planner {i}") for i in range(2)]
    for t in threads:
        t.start()
    started.wait()

    def wait_plans(n: int) -> None:
        deadline = time.monotonic() + 20
        target = len(timings) + n
        while len(timings) < target:
            assert time.monotonic() < deadline, "planner threads stalled"
            stop.wait(0.005)

    try:
        wait_plans(10)
        swap_times = []
        for step in ("good", "bad", "real", "rollback", "range", "good2"):
            t0 = time.perf_counter()
            if step == "rollback":
                slot.rollback()
            elif step == "bad":
                r, m = releases["good2"]
                with pytest.raises(ReleaseRejected):
                    slot.offer(tampered(r, signature_hex="11" * 64), m)
            elif step == "range":
                with pytest.raises(ReleaseRejected):
                    slot.offer(*releases["range"])
            else:
                slot.offer(*releases[step])
            swap_times.append(time.perf_counter() - t0)
            wait_plans(20)
    finally:
        stop.set()
        for t in threads:
            t.join(30)

    p50 = statistics.median(timings)
    late_s = LATE_FACTOR * p50
    late = [t for t in timings if t > late_s]
    p99 = sorted(timings)[int(0.99 * (len(timings) - 1))]
    print(f"\nhot swap under load: {len(timings)} plans, {len(failures)} failed, {len(late)} late (>{late_s:.2f} s); "
          f"plan p50 {p50 * 1000:.1f} ms p99 {p99 * 1000:.1f} ms max {max(timings) * 1000:.1f} ms; "
          f"swap/verify {', '.join(f'{s * 1000:.0f}' for s in swap_times)} ms")
    assert failures == []
    assert late == []
    assert set(versions) == {DEFAULT_VERSION, "graspcnn-good", "graspcnn-real", "graspcnn-good2"}
    assert slot.version == "graspcnn-good2"
    assert slot.info().rejected_total == 2 and slot.info().accepted_total == 3
