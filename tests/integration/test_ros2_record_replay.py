"""`leafgrasp record` and `leafgrasp replay` against a real grasp service on a real router.

Perceived scenes go to the grasp service, which plans them live; the recording is read back with the
`mcap` reader and mcap-ros2-support's decoders (channels, ros2msg schemas, counts); replaying it
plans every recorded scene again and gets the live plan.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import AsyncIterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from services.cli import main as leafgrasp
from services.perception.pipeline import Perception
from services.ros2_bridge.record import Recording
from services.ros2_bridge.ros_types import Types, msgdef
from services.ros2_bridge.topics import GantryTopics
from services.sim.scenes import GeneratedScene
from services.site.replay import compare_plans, read_recording, replay_live, replay_offline
from shared.messages import MotionState
from shared.plan import GraspPlan
from shared.scene_wire import encode_scene
from shared.signing import generate_keypair
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, key_for
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.session import client_config, open_session
from tests.integration.conftest import RouterProcess, free_port
from tests.integration.test_perception_grasp_services import ServiceProcess
from tests.support.wait import async_wait_for

GANTRY, REPLAY = "rec1", "replay1"


@pytest.fixture
async def site(tmp_path: Path) -> AsyncIterator[tuple[RouterProcess, zenoh.Session]]:
    """A router, the live gantry's grasp service and a second one (gantry `REPLAY`) for replays."""
    router = RouterProcess(free_port())
    router.start()
    _private, public = generate_keypair(tmp_path / "keys")
    grasps = [ServiceProcess("services.grasp", {
        "LEAFGRASP_GANTRY_ID": gantry, "LEAFGRASP_ZENOH_CONNECT": router.endpoint, "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(tmp_path / gantry), "LEAFGRASP_GRASP_HTTP_PORT": str(port := free_port()),
        "LEAFGRASP_GRASP_PUBLIC_KEY": str(public)}, port) for gantry in (GANTRY, REPLAY)]
    session = open_session(client_config(router.endpoint, connect_timeout_ms=10_000), attempts=2)
    try:
        for grasp in grasps:
            grasp.wait_ready(time.monotonic() + 90)
        yield router, session
    finally:
        for grasp in grasps:
            grasp.stop(tmp_path)
        session.close()
        router.kill()


_PLAN_WAIT_S = 15.0  # room for one scene's planning on a loaded machine before it is put again


@pytest.mark.anyio
async def test_recorded_scenes_replay_to_the_live_plans(
        site: tuple[RouterProcess, zenoh.Session], small_scenes: list[GeneratedScene], tmp_path: Path) -> None:
    router, session = site
    scenes = [Perception().perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration, scene_id=f"rec-{g.name}",
                                    plant_id=f"P{i}") for i, g in enumerate(small_scenes[:2])]
    out = tmp_path / "site.mcap"
    topics = GantryTopics(GANTRY)
    recording = Recording(router.endpoint, out, gantry=GANTRY)
    await recording.start()
    live: dict[str, GraspPlan] = {}
    async with AsyncSubscriber(session, key_for(GANTRY, Topic.GRASP_PLAN), maxsize=16) as plans:
        # Motion's state until the recorder has one: its subscriptions have reached the router.
        state = MotionState(gantry_id=GANTRY, connected=True, homed=True, state="Idle",
                            at=datetime.now(UTC),
                            position_mm={"X": 1.0, "Y": 2.0, "Z": 3.0})

        def state_seen() -> bool:
            session.put(key_for(GANTRY, Topic.MOTION_STATE), encode(state))
            return recording.summary.counts[topics.joints] > 0

        await async_wait_for(state_seen, timeout_s=10, interval_s=0.05, what="the recorder's first state")
        for scene in scenes:
            # Until grasp plans it: a new publisher's route to grasp takes a moment, so a put that got
            # no plan is put again, but only after planning's own time on a loaded machine (a re-put
            # after 2 s, beside two busy cores, had the recorder record one scene twice).
            payload = encode_scene(scene)

            async def planned(sid: str = scene.info.scene_id, data: bytes = payload) -> bool:
                if sid not in live:
                    # BLOCK: with Zenoh's default (DROP) the router may drop a multi-MB scene for the
                    # recorder while grasp still gets it, beside busy cores (the recording then held
                    # one scene of two); this test is about what a recording holds, not transport loss.
                    session.put(key_for(GANTRY, Topic.PERCEPTION_SCENE), data,
                                congestion_control=zenoh.CongestionControl.BLOCK)
                    try:
                        plan, _ = decode((await plans.recv(timeout_s=_PLAN_WAIT_S)).payload.to_bytes(), GraspPlan)
                        live[plan.scene] = plan
                    except TimeoutError:
                        return False
                return sid in live

            await async_wait_for(planned, timeout_s=60, what=f"grasp's plan of {scene.info.scene_id}")
        await async_wait_for(lambda: recording.summary.counts[topics.plan_wire] >= len(live), timeout_s=20,
                             what="every plan recorded")
    summary = await recording.stop()
    assert summary.errors == 0
    assert summary.counts[topics.plan_wire] == len(live) == 2

    # Read back with the mcap reader: channels, ros2msg schemas, counts, and every message decodes.
    counts: Counter[str] = Counter()
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        channels = reader.get_summary().channels
        schemas = reader.get_summary().schemas
        for channel in channels.values():
            schema = schemas[channel.schema_id]
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert schema.data.decode() == msgdef(schema.name)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            assert message.log_time > 0 and schema is not None
            if channel.topic == topics.plan:
                assert decoded.scene_id in live and decoded.status == live[decoded.scene_id].status
    by_topic = {c.topic: schemas[c.schema_id].name for c in channels.values()}
    assert by_topic[topics.plan] == Types.GRASP_PLAN and by_topic[topics.depth] == Types.IMAGE
    assert by_topic[topics.scene_wire] == Types.WIRE_MESSAGE and by_topic["/tf"] == Types.TF_MESSAGE
    assert counts == summary.counts
    assert counts[topics.scene_wire] == counts[topics.depth] == 2
    assert counts[topics.plan] == counts[topics.candidates] == 2
    assert counts[topics.grasp_pose] == sum(p.grasp is not None for p in live.values())

    # Replay: every recorded scene planned again gives the live plan.
    recorded = read_recording(out)
    assert [r.scene.info.scene_id for r in recorded] == [s.info.scene_id for s in scenes]
    results = replay_offline(recorded)
    assert [r.differences for r in results] == [[], []]
    assert all(r.recorded == live[r.scene_id] for r in results)
    assert leafgrasp(["replay", str(out), "--json", str(tmp_path / "replay.json")]) == 0
    # … and so does a grasp service that never saw them, fed over Zenoh.
    served = await replay_live(recorded, router.endpoint, REPLAY)
    assert [r.differences for r in served] == [[], []]
    assert all(r.replayed.plan_id != r.recorded.plan_id for r in served)  # planned again, not the live answer

    # The comparison is not blind: a different decision is reported.
    changed = live[scenes[0].info.scene_id].model_copy(update={"leaf_id": 99, "decided_by": "other"})
    assert len(compare_plans(live[scenes[0].info.scene_id], changed)) == 2


def test_the_record_command_writes_a_readable_file(zenoh_router: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """`leafgrasp record --duration` on a quiet site: a valid (empty) ros2 MCAP and a summary line."""
    out = tmp_path / "quiet.mcap"
    assert leafgrasp(["record", "--out", str(out), "--duration", "0.5", "--connect", zenoh_router]) == 0
    assert "0 messages on 0 channels" in capsys.readouterr().out
    with out.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        assert list(reader.iter_messages()) == []
    assert leafgrasp(["record", "--out", str(out), "--duration", "-1", "--connect", zenoh_router]) == 2
