"""What one gantry's LeafGrasp messages become as ROS 2 messages: the one translation the live bridge
and the MCAP recorder share (so a recording holds exactly what ROS tools saw live).

`GantryMirror` decodes a LeafGrasp wire payload and returns the CDR-encoded ROS 2 messages it maps
to. It keeps the last few scenes' depth maps, so a plan's candidates can be drawn in 3D. Not
thread-safe: call it from one thread at a time (CPU-bound; run it off the event loop).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from services.ros2_bridge import translate
from services.ros2_bridge.ros_types import Types, serialize
from services.ros2_bridge.topics import TF_TOPIC, GantryTopics
from shared.calibration import StereoCalibration
from shared.machine.kinematics import MotionCalibration
from shared.messages import MotionState, StereoFrameInfo
from shared.plan import GraspPlan
from shared.scene_wire import decode_scene
from shared.wire import decode
from shared.zenoh_io.keys import Topic

__all__ = ["GantryMirror", "RosMessage", "MIRRORED"]

# The LeafGrasp topics the mirror reads, per gantry.
MIRRORED = (Topic.PERCEPTION_FRAME, Topic.PERCEPTION_SCENE, Topic.GRASP_PLAN, Topic.MOTION_STATE)
_SCENES_KEPT = 4  # a plan follows its scene within one cycle; a few cover late plans


@dataclass(frozen=True)
class RosMessage:
    topic: str
    ros_type: str
    cdr: bytes
    stamp_ns: int  # the message's header stamp (ns since the epoch): MCAP's publish time


def _ns(stamp: object) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


class GantryMirror:
    def __init__(self, gantry_id: str, calibration: MotionCalibration, *, images: bool = True) -> None:
        self.topics = GantryTopics(gantry_id)
        self.frames = translate.Frames(gantry_id)
        self.calibration = calibration
        self.images = images
        self._scenes: OrderedDict[str, tuple[np.ndarray, StereoCalibration]] = OrderedDict()
        # Plans whose scene has not arrived: each topic has its own subscriber, so a plan can be
        # translated before the scene it was made from; its markers are drawn when the scene comes.
        self._plans_waiting: OrderedDict[str, tuple[GraspPlan, object]] = OrderedDict()

    def translate(self, topic: str, payload: bytes, *, received_ns: int | None = None) -> list[RosMessage]:
        """The ROS 2 messages of one LeafGrasp sample on per-gantry `topic` (a `Topic` value), stamped
        with their capture time where the message has one, else `received_ns` (ns since the epoch);
        BadInput for a payload that does not decode."""
        now = time.time_ns() if received_ns is None else received_ns
        if topic == Topic.PERCEPTION_FRAME:
            return self._frame(payload)
        if topic == Topic.PERCEPTION_SCENE:
            return self._scene(payload, now)
        if topic == Topic.GRASP_PLAN:
            return self._plan(payload, now)
        if topic == Topic.MOTION_STATE:
            return self._state(payload)
        raise ValueError(f"the mirror does not translate {topic!r}")

    @staticmethod
    def _out(topic: str, ros_type: str, message: object, stamp: object) -> RosMessage:
        return RosMessage(topic, ros_type, serialize(message, ros_type), _ns(stamp))

    def _frame(self, payload: bytes) -> list[RosMessage]:
        info, arrays = decode(payload, StereoFrameInfo, only=("left_bgr",) if self.images else ())
        stamp = translate.stamp_of(info.captured_at)
        out = [self._out(self.topics.camera_info, Types.CAMERA_INFO,
                         translate.camera_info(info.calibration, stamp, self.frames.camera), stamp)]
        left = arrays.get("left_bgr")
        if self.images and left is not None:
            out.append(self._out(self.topics.image, Types.IMAGE,
                                 translate.image_bgr(left, stamp, self.frames.camera), stamp))
        return out

    def _scene(self, payload: bytes, now: int) -> list[RosMessage]:
        scene = decode_scene(payload)
        self._scenes[scene.info.scene_id] = (scene.depth_m, scene.info.calibration)
        while len(self._scenes) > _SCENES_KEPT:
            self._scenes.popitem(last=False)
        out: list[RosMessage] = []
        if self.images:
            stamp = translate.stamp_of(now)
            out.append(self._out(self.topics.depth, Types.IMAGE,
                                 translate.depth_image(scene.depth_m, stamp, self.frames.camera), stamp))
        waiting = self._plans_waiting.pop(scene.info.scene_id, None)
        if waiting is not None:
            plan, plan_stamp = waiting
            out.append(self._markers(plan, plan_stamp))
        return out

    def _markers(self, plan: GraspPlan, stamp: object) -> RosMessage:
        depth, calibration = self._scenes.get(plan.scene, (None, None))
        return self._out(self.topics.candidates, Types.MARKER_ARRAY,
                         translate.candidate_markers(plan, depth, calibration, stamp, self.frames.camera), stamp)

    def _plan(self, payload: bytes, now: int) -> list[RosMessage]:
        plan, _ = decode(payload, GraspPlan)
        stamp = translate.stamp_of(now)
        if plan.scene not in self._scenes and plan.candidates:
            self._plans_waiting[plan.scene] = (plan, stamp)
            while len(self._plans_waiting) > _SCENES_KEPT:
                self._plans_waiting.popitem(last=False)
        out = [self._out(self.topics.plan, Types.GRASP_PLAN,
                         translate.grasp_plan_msg(plan, stamp, self.frames.camera), stamp),
               self._markers(plan, stamp)]
        pose = translate.grasp_pose(plan, stamp, self.frames.camera)
        if pose is not None:
            out.append(self._out(self.topics.grasp_pose, Types.POSE_STAMPED, pose, stamp))
        return out

    def _state(self, payload: bytes) -> list[RosMessage]:
        state, _ = decode(payload, MotionState)
        stamp = translate.stamp_of(state.at)
        return [self._out(self.topics.joints, Types.JOINT_STATE, translate.joint_state(state, stamp), stamp),
                self._out(TF_TOPIC, Types.TF_MESSAGE,
                          translate.tool_camera_tf(state, self.calibration, stamp, self.frames), stamp)]
