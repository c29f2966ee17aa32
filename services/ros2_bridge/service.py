"""The bridge service: follows one gantry's LeafGrasp keys and republishes them as ROS 2 topics on
rmw_zenoh keys, as a ROS 2 node (``/<gantry>/leafgrasp_bridge``) of its own Zenoh session; and
forwards ROS 2 e-stops (std_msgs/Empty on ``/<gantry>/estop``) to motion's e-stop key.

The e-stop takes the same road as every other Zenoh e-stop: a put on ``leafgrasp/<g>/motion/estop``
from this service's own (authenticated) session, which motion honours whatever it says. Decoding,
translating and serialising run on one worker thread; the newest samples win when it falls behind
(every subscription drops its oldest sample when full).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor

import zenoh
from prometheus_client import CollectorRegistry, Counter
from pydantic import BaseModel

from services.ros2_bridge.mirror import MIRRORED, GantryMirror, RosMessage
from services.ros2_bridge.participant import RosParticipant, RosPublisher
from services.ros2_bridge.ros_types import Types
from services.ros2_bridge.settings import Ros2BridgeSettings
from shared.messages import EstopRequest
from shared.wire import encode
from shared.zenoh_io.keys import Topic
from shared.zenoh_io.node import ZenohNode

__all__ = ["BridgeStatus", "Ros2BridgeService", "TopicStatus"]

log = logging.getLogger(__name__)

# Queue depth per LeafGrasp topic: a frame or a scene is ~5–11 MB, only the newest matters.
_QUEUE = {Topic.PERCEPTION_FRAME: 2, Topic.PERCEPTION_SCENE: 2, Topic.GRASP_PLAN: 8, Topic.MOTION_STATE: 4}


class TopicStatus(BaseModel):
    topic: str
    ros_type: str
    key: str
    published: int
    published_bytes: int


class BridgeStatus(BaseModel):
    gantry_id: str
    domain: int
    node: str
    node_token: str | None
    topics: list[TopicStatus]
    estop_topic: str
    estop_key: str | None
    estops_forwarded: int
    translate_errors: int


class Ros2BridgeService:
    def __init__(self, settings: Ros2BridgeSettings, *, registry: CollectorRegistry) -> None:
        self.settings = settings
        self.registry = registry
        self.mirror = GantryMirror(settings.gantry_id, settings.motion_calibration(), images=settings.images)
        self.node = ZenohNode(service="ros2_bridge", gantry_id=settings.gantry_id, endpoint=settings.zenoh_connect,
                              declare=self._declare, log=log, credentials=settings.zenoh_auth())
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ros2-bridge")
        self.participant: RosParticipant | None = None
        self._publishers: dict[str, RosPublisher] = {}
        self.estops_forwarded = 0
        self.translate_errors = 0
        self._stopping = False
        self._published = Counter("leafgrasp_ros2_messages_total", "ROS 2 messages published, by topic",
                                  ["topic"], registry=registry)
        self._estops = Counter("leafgrasp_ros2_estops_total", "ROS 2 e-stops forwarded to motion", registry=registry)

    async def start(self) -> None:
        self.node.start()

    async def stop(self) -> None:
        # Translations in flight finish first; then the tokens go while the session is still open
        # (ROS tools see the node leave at once), then the session.
        self._stopping = True
        await asyncio.to_thread(self._pool.shutdown, wait=True)
        if self.participant is not None:
            self.participant.close()
            self.participant = None
        await self.node.stop()

    def readiness(self) -> dict[str, bool]:
        return {"zenoh": self.node.ready, "ros2": self.participant is not None}

    async def _declare(self, node: ZenohNode) -> None:
        session = node.session  # set before `declare` runs
        assert session is not None
        topics = self.mirror.topics
        participant = RosParticipant(session, domain=self.settings.domain, namespace=topics.namespace,
                                     node=self.settings.node_name)
        for topic, ros_type in topics.published().items():
            self._publishers[topic] = participant.publisher(topic, ros_type)
        estop = participant.subscription(topics.estop, Types.EMPTY)
        self.participant = participant
        node.subscribe(estop.key, self._on_ros_estop, maxsize=16, name="ros2 estop subscriber")
        for topic in MIRRORED:
            node.subscribe(node.key(topic), self._handler(topic), maxsize=_QUEUE[topic], name=f"ros2 mirror {topic}")
        log.info("ROS 2 node %s/%s in domain %d: %d topics", topics.namespace, self.settings.node_name,
                 self.settings.domain, len(self._publishers))

    def _handler(self, topic: Topic) -> Callable[[bytes], Awaitable[None]]:
        async def handle(payload: bytes) -> None:
            if self._stopping:
                return
            received_ns = time.time_ns()
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(self._pool, self._translate_and_put, topic, payload, received_ns)

        return handle

    def _translate_and_put(self, topic: Topic, payload: bytes, received_ns: int) -> None:
        # Worker thread: decode, translate, serialise and hand the bytes to Zenoh.
        try:
            messages: list[RosMessage] = self.mirror.translate(topic, payload, received_ns=received_ns)
        except Exception:
            self.translate_errors += 1
            log.exception("could not translate a sample of %s", topic)
            return
        for message in messages:
            publisher = self._publishers.get(message.topic)
            if publisher is None:
                continue
            try:
                publisher.put(message.cdr)
            except zenoh.ZError as exc:  # the session is closing under us: nothing left to tell
                log.warning("could not publish on %s: %s", message.topic, exc)
                return
            self._published.labels(message.topic).inc()

    async def _on_ros_estop(self, payload: bytes) -> None:
        # An e-stop is honoured whatever its payload says: an Empty has nothing worth checking.
        topic = self.mirror.topics.estop
        request = EstopRequest(reason=f"ROS 2 e-stop on {topic}", source="ros2")
        sent = self.node.put(self.node.key(Topic.MOTION_ESTOP), encode(request),
                             priority=zenoh.Priority.REAL_TIME, express=True)
        if sent:
            self.estops_forwarded += 1
            self._estops.inc()
            log.error("e-stop from ROS 2 (%s) forwarded to motion", topic)
        else:
            log.error("e-stop from ROS 2 (%s) could not be forwarded: not connected to zenoh", topic)

    def status(self) -> BridgeStatus:
        participant = self.participant
        estop = participant.subscriptions.get(self.mirror.topics.estop) if participant else None
        return BridgeStatus(
            gantry_id=self.settings.gantry_id, domain=self.settings.domain,
            node=f"{self.mirror.topics.namespace}/{self.settings.node_name}",
            node_token=participant.node_token_key if participant else None,
            topics=[TopicStatus(topic=p.topic, ros_type=p.ros_type, key=p.key, published=p.published,
                                published_bytes=p.published_bytes) for p in self._publishers.values()],
            estop_topic=self.mirror.topics.estop, estop_key=estop.key if estop else None,
            estops_forwarded=self.estops_forwarded, translate_errors=self.translate_errors)
