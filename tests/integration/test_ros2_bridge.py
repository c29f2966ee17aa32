"""The ROS 2 bridge as a process on a real router, seen the way a ROS 2 node on rmw_zenoh_cpp sees it:
a plain Zenoh subscriber on ``<domain>/**`` and a liveliness subscriber on ``@ros2_lv/<domain>/**``.
Payloads are decoded with mcap-ros2-support, attachments with zenoh.ext (neither is what encodes them).
An Empty put on the e-stop topic, as a ROS node would, reaches motion's e-stop key.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from mcap_ros2._dynamic import generate_dynamic
from zenoh.ext import Int64, z_deserialize

from services.ros2_bridge import rmw
from services.ros2_bridge.ros_types import Types, dds_type_name, msgdef, type_hash
from services.ros2_bridge.topics import GantryTopics
from shared.calibration import StereoCalibration
from shared.messages import EstopRequest, MotionState, StereoFrameInfo
from shared.plan import Candidate, Grasp, GraspPlan, GraspScores
from shared.scene import LeafScene, SceneInfo
from shared.scene_wire import encode_scene
from shared.wire import EncodedImage, decode, encode
from shared.zenoh_io.keys import Topic, key_for
from shared.zenoh_io.session import client_config, open_session
from tests.integration.conftest import RouterProcess, free_port
from tests.integration.test_perception_grasp_services import ServiceProcess
from tests.support.wait import wait_for

GANTRY, DOMAIN = "rb1", 17
CAL = StereoCalibration(width=80, height=60, fx=70.0, fy=70.0, cx=39.5, cy=29.5, baseline_m=0.08)
_KEY = re.compile(r"^(?P<domain>\d+)/(?P<topic>.+)/(?P<type>\w+::msg::dds_::\w+_)/(?P<hash>RIHS01_[0-9a-f]{64})$")


@dataclass
class Seen:
    """What a plain Zenoh subscriber saw: samples per key (payload, attachment) and liveliness keys."""

    samples: dict[str, list[tuple[bytes, bytes | None]]] = field(default_factory=dict)
    tokens: set[str] = field(default_factory=set)
    estops: list[bytes] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.samples.setdefault(str(sample.key_expr), []).append((sample.payload.to_bytes(), attachment))

    def on_token(self, sample: zenoh.Sample) -> None:
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(str(sample.key_expr))
            else:
                self.tokens.discard(str(sample.key_expr))

    def topics(self) -> dict[str, str]:
        with self.lock:
            return {m["topic"]: k for k in self.samples if (m := _KEY.match(k))}


@pytest.fixture
def bridge(tmp_path: Path) -> Iterator[tuple[zenoh.Session, ServiceProcess, Seen]]:
    router = RouterProcess(free_port())
    router.start()
    session = open_session(client_config(router.endpoint, connect_timeout_ms=10_000), attempts=2)
    seen = Seen()
    subs = [session.declare_subscriber(f"{DOMAIN}/**", seen.on_sample),
            session.liveliness().declare_subscriber(f"@ros2_lv/{DOMAIN}/**", seen.on_token, history=True),
            session.declare_subscriber(key_for(GANTRY, Topic.MOTION_ESTOP),
                                       lambda s: seen.estops.append(s.payload.to_bytes()))]
    port = free_port()
    proc = ServiceProcess("services.ros2_bridge", {
        "LEAFGRASP_GANTRY_ID": GANTRY, "LEAFGRASP_ZENOH_CONNECT": router.endpoint, "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(tmp_path), "LEAFGRASP_ROS2_BRIDGE_HTTP_PORT": str(port),
        "LEAFGRASP_ROS2_BRIDGE_DOMAIN": str(DOMAIN)}, port)
    try:
        proc.wait_ready(time.monotonic() + 60)
        yield session, proc, seen
    finally:
        proc.stop(tmp_path)
        for sub in subs:
            sub.undeclare()
        session.close()
        router.kill()


def _decoded(ros_type: str, payload: bytes):  # type: ignore[no-untyped-def]
    return generate_dynamic(ros_type, msgdef(ros_type))[ros_type](payload)


def test_a_ros_node_sees_the_gantry(bridge: tuple[zenoh.Session, ServiceProcess, Seen]) -> None:
    session, proc, seen = bridge
    topics = GantryTopics(GANTRY)
    expected = topics.published()
    # Discovery: the node and one publisher token per topic, one subscription token (the e-stop).
    wait_for(lambda: len(seen.tokens) >= len(expected) + 2, timeout_s=10, what="the bridge's liveliness tokens")
    by_kind: dict[str, list[list[str]]] = {}
    for token in seen.tokens:
        parts = token.split("/")
        assert parts[0] == "@ros2_lv" and parts[1] == str(DOMAIN) and all(parts), token
        by_kind.setdefault(parts[5], []).append(parts)
    (node,) = by_kind["NN"]
    assert len(node) == 9 and node[6:] == ["%", f"%{GANTRY}", "leafgrasp_bridge"] and node[3] == node[4]
    zid, nid = node[2], node[3]
    published = {p[9].replace("%", "/"): (p[10], p[11]) for p in by_kind["MP"]}
    assert published == {t: (dds_type_name(ty), type_hash(ty)) for t, ty in expected.items()}
    assert all(p[2] == zid and p[3] == nid and len(p) == 13 for p in by_kind["MP"] + by_kind["MS"])
    (estop_token,) = by_kind["MS"]
    assert estop_token[9] == f"%{GANTRY}%estop" and estop_token[10] == "std_msgs::msg::dds_::Empty_"

    rng = np.random.default_rng(5)
    left = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 0.5, (60, 80)).astype(np.float32)
    at = datetime.now(UTC)
    info = SceneInfo(scene_id="s-rb1", calibration=CAL, leaves=[], depth_backend="t", segmentation_backend="t")
    plan = GraspPlan(scene="s-rb1", plan_id="p1", status="ok", leaf_id=1,
                     grasp=Grasp(pixel=(40.0, 30.0), point_m=(0.0, 0.0, 0.4), approach=(0.0, 0.0, 1.0), score=0.9,
                                 scores=GraspScores(geometric=0.9)),
                     candidates=[Candidate(pixel=(40, 30), geometric=0.9, score=0.9)])
    state = MotionState(gantry_id=GANTRY, connected=True, homed=True, state="Idle", at=at,
                        position_mm={"X": 100.0, "Y": 200.0, "Z": 50.0, "A": 0.0, "B": 0.0, "C": 0.0})
    messages = [
        (Topic.PERCEPTION_SCENE, encode_scene(LeafScene(info, depth, np.zeros((60, 80), np.uint16),
                                                        np.zeros((60, 80), bool)))),
        (Topic.PERCEPTION_FRAME, encode(StereoFrameInfo(frame_id="f", captured_at=at, calibration=CAL),
                                        images={"left_bgr": EncodedImage(left), "right_bgr": EncodedImage(left)})),
        (Topic.GRASP_PLAN, encode(plan)),
        (Topic.MOTION_STATE, encode(state)),
        (Topic.MOTION_STATE, encode(state)),
    ]
    for topic, payload in messages:
        session.put(key_for(GANTRY, topic), payload)
    wanted = {t.strip("/") for t in expected}

    def sample(topic: str):  # type: ignore[no-untyped-def]
        return _decoded(expected[topic], seen.samples[seen.topics()[topic.strip("/")]][-1][0])

    def all_arrived() -> bool:  # a sample on every topic, both states, and the plan's markers placed
        found = seen.topics()
        joints = found.get(topics.joints.strip("/"))
        # The plan may be translated before its scene (one subscriber per topic): its candidate
        # markers then come a second time, placed, once the scene is in.
        return (wanted <= set(found) and joints is not None and len(seen.samples[joints]) >= 2
                and len(sample(topics.candidates).markers) == 3)

    wait_for(all_arrived, timeout_s=10, what="a sample on every ROS 2 topic, both joint states, placed markers")

    for topic, key in seen.topics().items():
        m = _KEY.match(key)
        assert m and m["domain"] == str(DOMAIN)
        ros_type = expected["/" + topic]
        assert m["hash"] == type_hash(ros_type)
        for index, (payload, attachment) in enumerate(seen.samples[key]):
            assert payload[:4] == b"\x00\x01\x00\x00", key
            assert attachment is not None and len(attachment) == 33, key
            seq, stamp_ns, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(attachment))
            assert int(seq) == index + 1 and abs(int(stamp_ns) / 1e9 - time.time()) < 60
            token = next(t for t in seen.tokens if t.split("/")[5] == "MP" and
                         t.split("/")[9] == rmw.mangle("/" + topic))
            assert gid == rmw.gid_of(token)
    assert len(seen.samples[seen.topics()[topics.joints.strip("/")]]) == 2

    assert bytes(sample(topics.image).data) == left.tobytes()
    np.testing.assert_array_equal(np.frombuffer(bytes(sample(topics.depth).data), "<f4").reshape(60, 80), depth)
    assert sample(topics.plan).scene_id == "s-rb1"
    assert sample(topics.grasp_pose).pose.position.z == 0.4
    assert [m.ns for m in sample(topics.candidates).markers] == ["candidates", "candidates", "grasp"]

    # An e-stop from ROS 2: std_msgs/Empty on the documented topic, put the way rmw_zenoh puts it.
    estop_key = rmw.data_key(DOMAIN, topics.estop, Types.EMPTY, type_hash(Types.EMPTY))
    session.put(estop_key, b"\x00\x01\x00\x00\x00", attachment=rmw.attachment(1, time.time_ns(), bytes(16)))
    wait_for(lambda: seen.estops, timeout_s=10, what="the e-stop forwarded to motion's key")
    request, _ = decode(seen.estops[0], EstopRequest)
    assert request.source == "ros2" and topics.estop in request.reason
    status = httpx.get(f"{proc.url}/v1/bridge").json()
    assert status["estops_forwarded"] == 1 and status["translate_errors"] == 0
    assert status["estop_key"] == estop_key
