"""`leafgrasp record`: the site's traffic into an MCAP file with ROS 2 schemas (profile ``ros2``,
schema encoding ``ros2msg``, message encoding ``cdr``), openable in Foxglove, Lichtblick and
``ros2 bag``.

Each gantry's LeafGrasp samples go through the bridge's own translation (`GantryMirror`): the file
holds the very topics the bridge shows live. Scenes, plans and outcomes are also kept byte for
byte as ``leafgrasp_msgs/msg/WireMessage`` on ``/<g>/leafgrasp/{scene,plan,outcome}``, so that
`leafgrasp replay` can feed a recorded scene back to a grasp planner and compare its plan.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections import Counter
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zenoh
from mcap.writer import CompressionType, Writer

from services.ros2_bridge.mirror import MIRRORED, GantryMirror, RosMessage
from services.ros2_bridge.ros_types import ROS_DISTRO, Types, msgdef, serialize
from services.ros2_bridge.topics import GantryTopics
from services.ros2_bridge.translate import stamp_of, wire_message
from shared.errors import BadInput, LeafGraspError
from shared.machine.kinematics import MotionCalibration, default_motion_calibration
from shared.wire import read_schema
from shared.zenoh_io.keys import ROOT, Topic
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.session import client_config, close_session, open_session_async

__all__ = ["McapRecorder", "RecordSummary", "Recording", "record"]

log = logging.getLogger(__name__)

# Kept byte for byte beside their ROS 2 form (what replay reads).
_WIRE = {Topic.PERCEPTION_SCENE: "scene_wire", Topic.GRASP_PLAN: "plan_wire", Topic.MOTION_OUTCOME: "outcome_wire"}
_RECORDED = (*MIRRORED, Topic.MOTION_OUTCOME)
# ros2 bag's reading of a channel's QoS (reliable, volatile, keep-last 10), so that `ros2 bag play`
# offers what the bridge offers.
_QOS_YAML = ("- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n"
             "    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n"
             "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
             "  avoid_ros_namespace_conventions: false\n")


@dataclass
class RecordSummary:
    path: Path
    counts: Counter[str] = field(default_factory=Counter)  # topic → messages
    types: dict[str, str] = field(default_factory=dict)  # topic → ROS type
    errors: int = 0
    duration_s: float = 0.0

    def lines(self) -> list[str]:
        total = sum(self.counts.values())
        out = [f"{self.path}: {total} messages on {len(self.counts)} channels in {self.duration_s:.1f} s"
               + (f", {self.errors} samples not translated" if self.errors else "")]
        out += [f"  {topic:40s} {self.types[topic]:38s} {n}" for topic, n in sorted(self.counts.items())]
        return out


class McapRecorder:
    """Translates and writes samples into one MCAP file; not thread-safe (one writer thread)."""

    def __init__(self, output: BinaryIO, path: Path, calibration: MotionCalibration | None = None) -> None:
        self.summary = RecordSummary(path)
        self._calibration = calibration or default_motion_calibration()
        self._writer = Writer(output, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="leafgrasp record")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: Counter[str] = Counter()
        self._mirrors: dict[str, GantryMirror] = {}

    def _channel(self, topic: str, ros_type: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._schemas.get(ros_type)
            if schema is None:
                schema = self._writer.register_schema(name=ros_type, encoding="ros2msg",
                                                      data=msgdef(ros_type).encode())
                self._schemas[ros_type] = schema
            channel = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema,
                                                    metadata={"offered_qos_profiles": _QOS_YAML})
            self._channels[topic] = channel
            self.summary.types[topic] = ros_type
        return channel

    def write(self, message: RosMessage, log_time_ns: int) -> None:
        self._sequence[message.topic] += 1
        self._writer.add_message(self._channel(message.topic, message.ros_type), log_time=log_time_ns,
                                 data=message.cdr, publish_time=message.stamp_ns,
                                 sequence=self._sequence[message.topic])
        self.summary.counts[message.topic] += 1

    def add_sample(self, key: str, payload: bytes, received_ns: int) -> None:
        """One LeafGrasp sample on `key` (``leafgrasp/<g>/<topic>``): its ROS 2 messages, and its wire copy."""
        parts = key.split("/", 2)
        if len(parts) != 3 or parts[0] != ROOT:
            return
        gantry, topic = parts[1], parts[2]
        mirror = self._mirrors.get(gantry)
        if mirror is None:
            mirror = self._mirrors[gantry] = GantryMirror(gantry, self._calibration)
        messages: list[RosMessage] = []
        try:
            if topic in _WIRE:
                stamp = stamp_of(received_ns)
                wire_topic = getattr(GantryTopics(gantry), _WIRE[Topic(topic)])
                cdr = serialize(wire_message(key, read_schema(payload), payload, stamp), Types.WIRE_MESSAGE)
                messages.append(RosMessage(wire_topic, Types.WIRE_MESSAGE, cdr, received_ns))
            if topic in MIRRORED:
                messages += mirror.translate(topic, payload, received_ns=received_ns)
        except (LeafGraspError, ValueError) as exc:
            self.summary.errors += 1
            log.warning("sample on %s not recorded: %s", key, exc)
        for message in messages:
            self.write(message, received_ns)

    def finish(self) -> RecordSummary:
        self._writer.finish()
        return self.summary


def _keys(gantry: str | None) -> Iterable[str]:
    for topic in _RECORDED:
        yield f"{ROOT}/{gantry or '*'}/{topic}"


class Recording:
    """A recording in progress: `start` opens the session, the file and the subscriptions; `summary`
    counts what was written so far; `stop` drains what arrived, closes the file and returns the summary."""

    def __init__(self, endpoint: str, out: Path, *, gantry: str | None = None,
                 calibration: MotionCalibration | None = None) -> None:
        self.endpoint, self.out, self.gantry = endpoint, out, gantry
        self._calibration = calibration
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="leafgrasp-record")
        self._session: zenoh.Session | None = None
        self._subs: list[AsyncSubscriber] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._recorder: McapRecorder | None = None
        self._output: BinaryIO | None = None
        self._started = 0.0

    @property
    def summary(self) -> RecordSummary:
        if self._recorder is None:
            raise RuntimeError("the recording has not started")
        return self._recorder.summary

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._session = await open_session_async(client_config(self.endpoint, connect_timeout_ms=5000), attempts=2)
        # The file is opened, written and closed on the writer thread (translation and compression too).
        self._output = await loop.run_in_executor(self._pool, lambda: self.out.open("wb"))
        output = self._output
        self._recorder = await loop.run_in_executor(
            self._pool, lambda: McapRecorder(output, self.out, self._calibration))
        self._started = time.monotonic()
        self._subs = [AsyncSubscriber(self._session, key, maxsize=256) for key in _keys(self.gantry)]
        self._tasks = [asyncio.create_task(self._follow(sub), name=f"record {sub.key_expr}") for sub in self._subs]

    async def _follow(self, sub: AsyncSubscriber) -> None:
        loop = asyncio.get_running_loop()
        recorder = self._recorder
        assert recorder is not None
        async for sample in sub:
            received_ns = time.time_ns()
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            del sample  # do not pin the sender's shared-memory buffer
            await loop.run_in_executor(self._pool, recorder.add_sample, key, payload, received_ns)

    async def stop(self) -> RecordSummary:
        loop = asyncio.get_running_loop()
        for sub in self._subs:
            sub.close()  # the followers write what they already hold, then end
        try:
            await asyncio.gather(*self._tasks)
        finally:
            recorder, output = self._recorder, self._output
            if recorder is not None:
                await loop.run_in_executor(self._pool, recorder.finish)
            if output is not None:
                await loop.run_in_executor(self._pool, output.close)
            self._pool.shutdown(wait=True)
            await close_session(self._session)
            self._session = None
        summary = self.summary
        summary.duration_s = time.monotonic() - self._started
        log.info("recorded %s (ROS 2 %s types)", self.out, ROS_DISTRO)
        return summary


async def record(endpoint: str, out: Path, *, duration_s: float | None = None, gantry: str | None = None,
                 until: asyncio.Event | None = None, calibration: MotionCalibration | None = None) -> RecordSummary:
    """Record every gantry's (or `gantry`'s) traffic until `duration_s` passed, `until` is set, or
    SIGINT/SIGTERM."""
    if duration_s is not None and duration_s <= 0:
        raise BadInput("--duration must be positive")
    stop = until or asyncio.Event()
    loop = asyncio.get_running_loop()
    signals = []
    with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread: no handlers
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
            signals.append(sig)
    recording = Recording(endpoint, out, gantry=gantry, calibration=calibration)
    await recording.start()
    try:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), duration_s)
    finally:
        summary = await recording.stop()
        for sig in signals:
            loop.remove_signal_handler(sig)
    return summary
