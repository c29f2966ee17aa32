"""The bridge's ROS 2 wire pieces against independent references.

- Type hashes: an RIHS01 implementation written here from REP 2011 / rosidl's rules (type
  description → JSON → SHA-256), fed the .msg texts, against the hashes ROS 2 Jazzy publishes in
  ``share/<pkg>/msg/<Name>.json`` and against what the bridge puts in its keys (rosbags).
- Attachments: zenoh's own serializer (`zenoh.ext`), the one rmw_zenoh's C++ side mirrors.
- GIDs: a value rmw_zenoh computed for a captured token.
- CDR payloads: decoded by mcap-ros2-support's decoder (its own CDR reader and .msg parser), not
  by rosbags, which encodes them.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from datetime import UTC, datetime

import numpy as np
import pytest
import zenoh
from mcap_ros2._dynamic import generate_dynamic
from zenoh.ext import Int64, z_deserialize, z_serialize

from services.ros2_bridge import rmw, translate
from services.ros2_bridge.mirror import GantryMirror
from services.ros2_bridge.ros_types import MSG_DIR, Types, dds_type_name, msgdef, serialize, type_hash
from services.ros2_bridge.topics import GantryTopics
from shared.calibration import StereoCalibration
from shared.machine.kinematics import default_motion_calibration, tool_pose_in_gantry
from shared.machine.limits import MachinePose
from shared.messages import MotionState, StereoFrameInfo
from shared.plan import Candidate, Grasp, GraspPlan, GraspScores, LeafSummary
from shared.scene import LeafScene, SceneInfo
from shared.scene_wire import encode_scene
from shared.wire import EncodedImage, encode
from shared.zenoh_io.keys import Topic

# ROS 2 Jazzy's published hashes (share/<package>/msg/<Name>.json, "type_hashes").
JAZZY_HASHES = {
    Types.IMAGE: "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    Types.CAMERA_INFO: "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    Types.JOINT_STATE: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    Types.TF_MESSAGE: "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    Types.POSE_STAMPED: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    Types.MARKER_ARRAY: "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    Types.EMPTY: "RIHS01_20b625256f32d5dbc0d04fee44f43c41e51c70d3502f84b4a08e7a9c26a96312",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
}

# ---------------------------------------------------------------------------------------------- RIHS01, from scratch
# type_description_interfaces/msg/FieldType.msg ids; arrays add 48, bounded sequences 96, sequences 144.
_IDS = {"int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
        "float32": 10, "float64": 11, "bool": 15, "byte": 16, "string": 17, "wstring": 18}
_FIELD = re.compile(r"^(?P<base>[A-Za-z_][\w/]*)(?:<=(?P<sbound>\d+))?(?:\[(?P<le><=)?(?P<n>\d*)\])?$")


def _field_type(spec: str, package: str) -> dict[str, object]:
    m = _FIELD.match(spec)
    assert m, spec
    base, nested = m["base"], ""
    if base in _IDS:
        tid = _IDS[base]
        if m["sbound"]:
            tid = 21 if base == "string" else 22
    else:
        tid = 1
        if "/" in base:
            pkg, name = base.split("/")[0], base.split("/")[-1]
        else:
            pkg, name = ("std_msgs", "Header") if base == "Header" else (package, base)
        nested = f"{pkg}/msg/{name}"
    capacity = 0
    if "[" in spec:
        if m["n"] == "":
            tid += 144
        elif m["le"]:
            tid, capacity = tid + 96, int(m["n"])
        else:
            tid, capacity = tid + 48, int(m["n"])
    return {"type_id": tid, "capacity": capacity, "string_capacity": int(m["sbound"] or 0),
            "nested_type_name": nested}


def _description(type_name: str, text: str) -> dict[str, object]:
    fields = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if "=" in tokens[1] or (len(tokens) > 2 and tokens[2].startswith("=")):
            continue  # a constant: not part of the type description
        fields.append({"name": tokens[1], "type": _field_type(tokens[0], type_name.split("/")[0])})
    if not fields:  # rosidl gives an empty message one placeholder member
        fields.append({"name": "structure_needs_at_least_one_member", "type": _field_type("uint8", "")})
    return {"type_name": type_name, "fields": fields}


def _texts_of_msgdef(type_name: str, text: str) -> dict[str, str]:
    """Each type's own text in a ros2msg concatenated definition."""
    blocks = re.split(r"^=+\s*$", text, flags=re.M)
    texts = {type_name: blocks[0]}
    for block in blocks[1:]:
        head, _, body = block.strip("\n").partition("\n")
        pkg, name = re.fullmatch(r"MSG: (\w+)/(?:msg/)?(\w+)", head.strip()).groups()  # type: ignore[union-attr]
        texts[f"{pkg}/msg/{name}"] = body
    return texts


def rihs01(type_name: str, texts: dict[str, str]) -> str:
    top = _description(type_name, texts[type_name])
    referenced: dict[str, dict[str, object]] = {}
    queue = [f["type"]["nested_type_name"] for f in top["fields"]]  # type: ignore[index,union-attr]
    while queue:
        name = queue.pop()
        if not name or name in referenced:
            continue
        referenced[name] = _description(name, texts[name])
        queue += [f["type"]["nested_type_name"] for f in referenced[name]["fields"]]  # type: ignore[index,union-attr]
    full = {"type_description": top, "referenced_type_descriptions": [referenced[n] for n in sorted(referenced)]}
    text = json.dumps(full, ensure_ascii=True, separators=(", ", ": "), sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


@pytest.mark.parametrize("ros_type", sorted(JAZZY_HASHES))
def test_standard_type_hashes_are_jazzys(ros_type: str) -> None:
    assert type_hash(ros_type) == JAZZY_HASHES[ros_type]
    assert rihs01(ros_type, _texts_of_msgdef(ros_type, msgdef(ros_type))) == JAZZY_HASHES[ros_type]


@pytest.mark.parametrize("name", ["GraspPlan", "WireMessage", "GraspCandidate", "LeafSummary"])
def test_leafgrasp_msgs_hashes_follow_from_the_shipped_msg_files(name: str) -> None:
    ros_type = f"leafgrasp_msgs/msg/{name}"
    texts = _texts_of_msgdef(ros_type, msgdef(ros_type))
    # The custom types' own texts come from the files in the repository, not from the generated schema.
    for path in MSG_DIR.glob("*.msg"):
        texts[f"leafgrasp_msgs/msg/{path.stem}"] = path.read_text()
    assert rihs01(ros_type, texts) == type_hash(ros_type)


# ---------------------------------------------------------------------------------------------- keys and tokens

def test_data_keys_follow_rmw_zenoh() -> None:
    assert dds_type_name(Types.IMAGE) == "sensor_msgs::msg::dds_::Image_"
    assert (rmw.data_key(7, "/g1/camera/left/image_raw", Types.IMAGE, JAZZY_HASHES[Types.IMAGE])
            == f"7/g1/camera/left/image_raw/sensor_msgs::msg::dds_::Image_/{JAZZY_HASHES[Types.IMAGE]}")
    assert rmw.data_key(0, "/tf", Types.TF_MESSAGE, "RIHS01_x") == "0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_x"
    for bad in ("", "/", "/a//b", "/a/*"):
        with pytest.raises(ValueError):
            rmw.data_key(0, bad, Types.IMAGE, "RIHS01_x")
    with pytest.raises(ValueError):
        rmw.data_key(233, "/a", Types.IMAGE, "RIHS01_x")


def test_liveliness_tokens_follow_rmw_zenoh() -> None:
    zid = "1b98790c445491809533e78cc3304fd5"
    assert rmw.node_token(3, zid, 0, "/g1", "leafgrasp_bridge") == f"@ros2_lv/3/{zid}/0/0/NN/%/%g1/leafgrasp_bridge"
    h = JAZZY_HASHES[Types.IMAGE]
    token = rmw.entity_token(3, zid, 0, 4, "MP", "/g1", "leafgrasp_bridge", "/g1/camera/left/image_raw",
                             Types.IMAGE, h, rmw.Qos())
    parts = token.split("/")
    # rmw_zenoh's Entity::make: 13 parts, none empty, in this order.
    assert len(parts) == 13 and all(parts)
    assert parts[:6] == ["@ros2_lv", "3", zid, "0", "4", "MP"]
    assert parts[6:9] == ["%", "%g1", "leafgrasp_bridge"]
    assert parts[9:12] == ["%g1%camera%left%image_raw", "sensor_msgs::msg::dds_::Image_", h]
    # reliable, volatile, keep-last (rmw_zenoh's defaults: empty), depth 10 (its default is 42), infinite durations
    assert parts[12] == "::,10:,:,:,,"
    assert rmw.Qos(reliability=2, durability=1, depth=42).keyexpr() == "2:1:,:,:,:,,"


def test_gid_is_xxh3_128_of_the_token_as_rmw_zenoh_computes_it() -> None:
    # A publisher token and the GID rmw_zenoh reported for it (captured from a running ROS 2 system).
    token = ("@ros2_lv/77/1b98790c445491809533e78cc3304fd5/0/10/MP/%/%/cam2image/%lyrg%image_raw/"
             "sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47/"
             "::2,10:,:,:,,/backends:cpu:")
    assert rmw.gid_of(token).hex() == "3d71c655915d7801d6885bcb18590281"


def test_attachment_is_zenoh_ext_serialised() -> None:
    gid = bytes(range(16))
    ours = rmw.attachment(42, 1_765_000_000_123_456_789, gid)
    assert len(ours) == 33 == rmw.ATTACHMENT_BYTES
    assert ours == z_serialize((Int64(42), Int64(1_765_000_000_123_456_789), gid)).to_bytes()
    seq, stamp, got = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(ours))
    assert (int(seq), int(stamp), got) == (42, 1_765_000_000_123_456_789, gid)
    assert rmw.parse_attachment(ours) == (42, 1_765_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        rmw.attachment(1, 1, b"short")


# ---------------------------------------------------------------------------------------------- CDR payloads

def decoder(ros_type: str):  # type: ignore[no-untyped-def]
    """mcap-ros2-support's decoder for `ros_type`, built from the ros2msg definition."""
    return generate_dynamic(ros_type, msgdef(ros_type))[ros_type]


CAL = StereoCalibration(width=64, height=48, fx=60.0, fy=61.0, cx=31.5, cy=23.5, baseline_m=0.08)
AT = datetime(2026, 12, 16, 12, 0, 0, 250_000, tzinfo=UTC)


def _plan() -> GraspPlan:
    return GraspPlan(
        scene="s1", plan_id="p1", cycle_id="c1", plant_id="A01", status="ok", leaf_id=2, mode="hybrid",
        decided_by="hybrid", model_version="m1", vertical="pose",
        grasp=Grasp(pixel=(10.0, 20.0), point_m=(0.01, -0.02, 0.4), approach=(0.0, 0.0, 1.0), score=0.8,
                    scores=GraspScores(geometric=0.7, cnn=0.9, cnn_confidence=0.6, cnn_weight=0.18), leaf_axis_rad=0.3),
        leaves=[LeafSummary(id=2, score=0.7, centroid_m=(0.0, 0.0, 0.4), area_cm2=12.0, pixels=300,
                            touches_border=False)],
        pareto_front=[2], candidates=[Candidate(pixel=(10, 20), geometric=0.7, cnn=0.9, confidence=0.6, weight=0.18,
                                                score=0.8), Candidate(pixel=(30, 40), geometric=0.5, score=0.5,
                                                                      rejected="stem")],
        timing_ms={"total": 12.5, "grasp": 3.0})


def test_every_mirrored_message_decodes_independently() -> None:
    mirror = GantryMirror("g1", default_motion_calibration())
    topics = GantryTopics("g1")
    rng = np.random.default_rng(1)
    left = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 0.5, (48, 64)).astype(np.float32)
    depth[0, 0] = np.nan
    frame = encode(StereoFrameInfo(frame_id="f1", captured_at=AT, calibration=CAL),
                   images={"left_bgr": EncodedImage(left), "right_bgr": EncodedImage(left)})
    info = SceneInfo(scene_id="s1", calibration=CAL, leaves=[], depth_backend="t", segmentation_backend="t")
    scene = encode_scene(LeafScene(info, depth, np.zeros((48, 64), np.uint16), np.zeros((48, 64), bool)))
    state = MotionState(gantry_id="g1", connected=True, homed=True, state="Idle", at=AT,
                        position_mm={"X": 450.0, "Y": 300.0, "Z": 120.0, "A": 90.0, "B": 0.0, "C": 0.0, "U": 2.0})
    out = {}
    for topic, payload in ((Topic.PERCEPTION_FRAME, frame), (Topic.PERCEPTION_SCENE, scene),
                           (Topic.GRASP_PLAN, encode(_plan())), (Topic.MOTION_STATE, encode(state))):
        for m in mirror.translate(topic, payload, received_ns=1_700_000_000_500_000_000):
            assert m.cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
            out[m.topic] = decoder(m.ros_type)(m.cdr)
    assert set(out) == set(topics.published())

    image = out[topics.image]
    assert (image.height, image.width, image.encoding, image.step) == (48, 64, "bgr8", 192)
    assert bytes(image.data) == left.tobytes()
    assert (image.header.stamp.sec, image.header.stamp.nanosec) == (int(AT.timestamp()), 250_000_000)
    assert image.header.frame_id == "g1/camera"
    ci = out[topics.camera_info]
    assert list(ci.k) == [60.0, 0, 31.5, 0, 61.0, 23.5, 0, 0, 1] and list(ci.p)[:4] == [60.0, 0, 31.5, 0]
    d = out[topics.depth]
    assert d.encoding == "32FC1" and d.step == 256
    np.testing.assert_array_equal(np.frombuffer(bytes(d.data), "<f4").reshape(48, 64), depth)

    pose = out[topics.grasp_pose].pose
    assert (pose.position.x, pose.position.y, pose.position.z) == (0.01, -0.02, 0.4)
    q = pose.orientation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    markers = out[topics.candidates].markers
    assert markers[0].action == 3  # DELETEALL first
    spheres = [m for m in markers if m.ns == "candidates" and m.action == 0]
    assert len(spheres) == 2 and spheres[1].text == "stem"
    z = float(depth[20, 10])
    assert math.isclose(spheres[0].pose.position.x, (10 - 31.5) * z / 60.0, rel_tol=1e-6)
    plan = out[topics.plan]
    assert (plan.scene_id, plan.status, plan.leaf_id, plan.has_grasp, list(plan.grasp_pixel)) == \
        ("s1", "ok", 2, True, [10.0, 20.0])
    assert [c.rejected for c in plan.candidates] == ["", "stem"] and math.isnan(plan.candidates[1].cnn)
    assert list(plan.timing_names) == ["grasp", "total"] and list(plan.timing_ms) == [3.0, 12.5]

    joints = out[topics.joints]
    assert list(joints.name) == ["x", "y", "z", "yaw", "pitch", "roll", "needle"]
    np.testing.assert_allclose(joints.position, [0.45, 0.3, 0.12, math.pi / 2, 0, 0, 0.002])
    tf = out["/tf"].transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in tf] == [("g1/gantry", "g1/tool"), ("g1/tool", "g1/camera")]
    expected = tool_pose_in_gantry(default_motion_calibration(), MachinePose(450.0, 300.0, 120.0, 90.0))
    t = tf[0].transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], expected[:3, 3])


def test_quaternions_rotate_like_their_matrices() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        if np.linalg.det(a) < 0:
            a[:, 0] *= -1
        x, y, z, w = translate.quaternion_xyzw(a)
        back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(back, a, atol=1e-9)


def test_empty_is_what_a_ros_node_sends_for_an_estop() -> None:
    from services.ros2_bridge.ros_types import typestore

    cdr = serialize(typestore().types[Types.EMPTY](), Types.EMPTY)
    assert cdr[:5] == b"\x00\x01\x00\x00\x00"  # header + the placeholder uint8
    decoder(Types.EMPTY)(cdr)


def test_wire_decode_can_skip_arrays() -> None:
    from shared.wire import decode

    left = np.full((48, 64, 3), 7, np.uint8)
    payload = encode(StereoFrameInfo(frame_id="f", captured_at=AT, calibration=CAL),
                     images={"left_bgr": EncodedImage(left), "right_bgr": EncodedImage(left)})
    _, arrays = decode(payload, StereoFrameInfo, only=("left_bgr",))
    assert list(arrays) == ["left_bgr"] and (arrays["left_bgr"] == 7).all()
    assert decode(payload, StereoFrameInfo, only=())[1] == {}


def test_a_plan_translated_before_its_scene_gets_its_candidates_when_the_scene_comes() -> None:
    # The bridge subscribes to each topic separately, so a plan can be translated before its scene.
    mirror = GantryMirror("g1", default_motion_calibration(), images=False)
    topics = GantryTopics("g1")
    depth = np.full((48, 64), 0.4, np.float32)
    info = SceneInfo(scene_id="s1", calibration=CAL, leaves=[], depth_backend="t", segmentation_backend="t")
    scene = encode_scene(LeafScene(info, depth, np.zeros((48, 64), np.uint16), np.zeros((48, 64), bool)))

    def spheres(messages: list) -> list:  # type: ignore[type-arg]
        (m,) = [m for m in messages if m.topic == topics.candidates]
        return [s for s in decoder(m.ros_type)(m.cdr).markers if s.ns == "candidates" and s.action == 0]

    early = mirror.translate(Topic.GRASP_PLAN, encode(_plan()), received_ns=1_700_000_000_000_000_000)
    assert spheres(early) == []  # no depth yet: nothing to place them at
    late = mirror.translate(Topic.PERCEPTION_SCENE, scene, received_ns=1_700_000_000_100_000_000)
    assert len(spheres(late)) == 2
    assert late[0].stamp_ns == 1_700_000_000_000_000_000  # the plan's stamp, not the scene's
    assert not [m for m in mirror.translate(Topic.PERCEPTION_SCENE, scene) if m.topic == topics.candidates]
