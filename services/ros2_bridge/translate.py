"""LeafGrasp's messages as ROS 2 messages (rosbags message objects), pure functions with no I/O.

Frames, per gantry ``g``: ``g/gantry`` (the gantry frame: X along the bed, Y across, Z up),
``g/tool`` (fingertip centre, +Z the approach) and ``g/camera`` (the left rectified camera, OpenCV
optical convention, which is also ROS's ``*_optical_frame`` convention). Units: metres, radians.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np

from services.ros2_bridge.ros_types import Types, typestore
from shared.calibration import StereoCalibration
from shared.machine.kinematics import MotionCalibration, tool_pose_in_gantry
from shared.machine.limits import MachinePose
from shared.messages import MotionState
from shared.plan import GraspPlan

__all__ = [
    "Frames",
    "JOINTS",
    "camera_info",
    "candidate_markers",
    "depth_image",
    "grasp_plan_msg",
    "grasp_pose",
    "image_bgr",
    "joint_state",
    "quaternion_xyzw",
    "stamp_of",
    "tool_camera_tf",
    "wire_message",
]

_NAN = float("nan")
# Joint names and the GRBL axis each one reads (positions reported in mm and degrees).
JOINTS: tuple[tuple[str, str], ...] = (("x", "X"), ("y", "Y"), ("z", "Z"), ("yaw", "A"), ("pitch", "B"),
                                       ("roll", "C"), ("needle", "U"))
_ANGULAR = {"A", "B", "C"}


def _t(name: str) -> Any:
    return typestore().types[name]


@dataclass(frozen=True)
class Frames:
    """The TF frame names of one gantry."""

    gantry_id: str

    @property
    def gantry(self) -> str:
        return f"{self.gantry_id}/gantry"

    @property
    def tool(self) -> str:
        return f"{self.gantry_id}/tool"

    @property
    def camera(self) -> str:
        return f"{self.gantry_id}/camera"


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def stamp_of(t: datetime | int) -> Any:
    """builtin_interfaces/Time of an aware datetime or of integer nanoseconds since the epoch (exact:
    a float of epoch seconds carries only ~0.25 µs)."""
    ns = (t - _EPOCH) // timedelta(microseconds=1) * 1000 if isinstance(t, datetime) else int(t)
    return _t("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(stamp: Any, frame_id: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def image_bgr(left_bgr: np.ndarray, stamp: Any, frame_id: str) -> Any:
    """sensor_msgs/Image ``bgr8`` of a uint8 H×W×3 image (OpenCV's channel order, no copy of pixels
    beyond the one CDR makes)."""
    if left_bgr.dtype != np.uint8 or left_bgr.ndim != 3 or left_bgr.shape[2] != 3:
        raise ValueError(f"a bgr8 image is uint8 H×W×3, got {left_bgr.dtype} {left_bgr.shape}")
    h, w, _ = left_bgr.shape
    data = np.ascontiguousarray(left_bgr).reshape(-1)
    return _t(Types.IMAGE)(header=_header(stamp, frame_id), height=h, width=w, encoding="bgr8",
                           is_bigendian=0, step=w * 3, data=data)


def depth_image(depth_m: np.ndarray, stamp: Any, frame_id: str) -> Any:
    """sensor_msgs/Image ``32FC1`` in metres, NaN where unknown (REP 118)."""
    if depth_m.ndim != 2:
        raise ValueError(f"a depth map is H×W, got {depth_m.shape}")
    h, w = depth_m.shape
    data = np.ascontiguousarray(depth_m, dtype="<f4").reshape(-1).view(np.uint8)
    return _t(Types.IMAGE)(header=_header(stamp, frame_id), height=h, width=w, encoding="32FC1",
                           is_bigendian=0, step=w * 4, data=data)


def camera_info(calibration: StereoCalibration, stamp: Any, frame_id: str) -> Any:
    """sensor_msgs/CameraInfo of the left rectified camera: no distortion, R = I, and P carrying the
    baseline as a right camera's would not (this is the left one: Tx = 0)."""
    c = calibration
    k = np.array([c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0])
    p = np.array([c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    roi = _t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _t(Types.CAMERA_INFO)(
        header=_header(stamp, frame_id), height=c.height, width=c.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=p, binning_x=0, binning_y=0, roi=roi)


def quaternion_xyzw(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a proper 3×3 rotation matrix (Shepperd's method: stable for every angle)."""
    m = np.asarray(rotation, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(v * v for v in q))
    x, y, z, w = (v / n for v in q)
    return (x, y, z, w) if w >= 0 else (-x, -y, -z, -w)


def _quaternion_msg(rotation: np.ndarray) -> Any:
    x, y, z, w = quaternion_xyzw(rotation)
    return _t("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)


def _point(p: Sequence[float] | np.ndarray) -> Any:
    return _t("geometry_msgs/msg/Point")(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _vector(p: Sequence[float] | np.ndarray) -> Any:
    return _t("geometry_msgs/msg/Vector3")(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _transform_stamped(pose: np.ndarray, stamp: Any, parent: str, child: str) -> Any:
    transform = _t("geometry_msgs/msg/Transform")(translation=_vector(pose[:3, 3]),
                                                  rotation=_quaternion_msg(pose[:3, :3]))
    return _t("geometry_msgs/msg/TransformStamped")(header=_header(stamp, parent), child_frame_id=child,
                                                    transform=transform)


def _machine_pose(position_mm: Mapping[str, float]) -> MachinePose:
    get = {k.upper(): float(v) for k, v in position_mm.items()}
    return MachinePose(get.get("X", 0.0), get.get("Y", 0.0), get.get("Z", 0.0),
                       get.get("A", 0.0), get.get("B", 0.0), get.get("C", 0.0))


def joint_state(state: MotionState, stamp: Any) -> Any:
    """sensor_msgs/JointState of the gantry's axes: x, y, z, needle in metres; yaw, pitch, roll in radians.
    Axes the controller did not report are left out."""
    position = {k.upper(): float(v) for k, v in state.position_mm.items()}
    names, values = [], []
    for joint, axis in JOINTS:
        if axis in position:
            names.append(joint)
            values.append(math.radians(position[axis]) if axis in _ANGULAR else position[axis] / 1000.0)
    return _t(Types.JOINT_STATE)(header=_header(stamp, ""), name=names, position=np.array(values, float),
                                 velocity=np.zeros(0), effort=np.zeros(0))


def tool_camera_tf(state: MotionState, calibration: MotionCalibration, stamp: Any, frames: Frames) -> Any:
    """tf2_msgs/TFMessage: gantry → tool (from the reported axes and motion's calibration) and
    tool → camera (the hand-eye calibration)."""
    tool = tool_pose_in_gantry(calibration, _machine_pose(state.position_mm))
    camera_in_tool = calibration.camera_to_tool.as_matrix()
    return _t(Types.TF_MESSAGE)(transforms=[
        _transform_stamped(tool, stamp, frames.gantry, frames.tool),
        _transform_stamped(camera_in_tool, stamp, frames.tool, frames.camera),
    ])


def _grasp_rotation(approach: Sequence[float] | np.ndarray, leaf_axis_rad: float) -> np.ndarray:
    """A frame whose Z is the approach direction and whose X follows the leaf's midrib as far as it is
    orthogonal to Z (the camera's X when the two are parallel)."""
    z = np.asarray(approach, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.array([math.cos(leaf_axis_rad), math.sin(leaf_axis_rad), 0.0])
    x = x - z * float(x @ z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def grasp_pose(plan: GraspPlan, stamp: Any, frame_id: str) -> Any | None:
    """geometry_msgs/PoseStamped of the chosen grasp in the camera frame; None when the plan has none."""
    if plan.grasp is None:
        return None
    g = plan.grasp
    pose = _t("geometry_msgs/msg/Pose")(position=_point(g.point_m),
                                        orientation=_quaternion_msg(_grasp_rotation(g.approach, g.leaf_axis_rad)))
    return _t(Types.POSE_STAMPED)(header=_header(stamp, frame_id), pose=pose)


def _colour(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return _t("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a)


def _marker(stamp: Any, frame_id: str, ns: str, marker_id: int, kind: int, action: int, position: Sequence[float] | np.ndarray,
            rotation: np.ndarray, scale: Sequence[float], colour: Any, text: str = "") -> Any:
    pose = _t("geometry_msgs/msg/Pose")(position=_point(position), orientation=_quaternion_msg(rotation))
    duration = _t("builtin_interfaces/msg/Duration")(sec=0, nanosec=0)
    texture = _t("sensor_msgs/msg/CompressedImage")(header=_header(stamp, ""), format="",
                                                    data=np.zeros(0, np.uint8))
    mesh = _t("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, np.uint8))
    return _t("visualization_msgs/msg/Marker")(
        header=_header(stamp, frame_id), ns=ns, id=marker_id, type=kind, action=action, pose=pose,
        scale=_vector(scale), color=colour, lifetime=duration, frame_locked=False, points=[], colors=[],
        texture_resource="", texture=texture, uv_coordinates=[], text=text, mesh_resource="", mesh_file=mesh,
        mesh_use_embedded_materials=False)


_SPHERE, _ARROW, _DELETEALL, _ADD = 2, 0, 3, 0
_CANDIDATE_DIAMETER_M = 0.006  # the needle array's 6 mm, so overlapping candidates read as such


def candidate_markers(plan: GraspPlan, depth_m: np.ndarray | None, calibration: StereoCalibration | None,
                      stamp: Any, frame_id: str) -> Any:
    """visualization_msgs/MarkerArray: a DELETEALL (the last plan's markers go), one sphere per candidate
    at its pixel's depth (green by score, grey when validation rejected it) and an arrow along the
    chosen grasp's approach. Candidates without depth at their pixel are left out."""
    eye = np.eye(3)
    markers = [_marker(stamp, frame_id, "candidates", 0, _SPHERE, _DELETEALL, (0, 0, 0), eye, (0, 0, 0),
                       _colour(0, 0, 0, 0))]
    if depth_m is not None and calibration is not None:
        h, w = depth_m.shape
        for index, cand in enumerate(plan.candidates):
            u, v = int(cand.pixel[0]), int(cand.pixel[1])
            if not (0 <= u < w and 0 <= v < h):
                continue
            z = float(depth_m[v, u])
            if not math.isfinite(z) or z <= 0:
                continue
            point = ((u - calibration.cx) * z / calibration.fx, (v - calibration.cy) * z / calibration.fy, z)
            score = max(0.0, min(1.0, float(cand.score)))
            colour = _colour(0.5, 0.5, 0.5, 0.6) if cand.rejected else _colour(1.0 - score, score, 0.1, 0.9)
            markers.append(_marker(stamp, frame_id, "candidates", index + 1, _SPHERE, _ADD, point, eye,
                                   (_CANDIDATE_DIAMETER_M,) * 3, colour, text=cand.rejected or ""))
    if plan.grasp is not None:
        # An arrow's shaft is its X axis: turn X onto the approach, ending at the grasp point.
        approach = np.asarray(plan.grasp.approach, float)
        rot = _grasp_rotation(approach, plan.grasp.leaf_axis_rad)[:, [2, 0, 1]]
        start = np.asarray(plan.grasp.point_m) - 0.05 * approach / np.linalg.norm(approach)
        markers.append(_marker(stamp, frame_id, "grasp", 0, _ARROW, _ADD, start, rot, (0.05, 0.004, 0.004),
                               _colour(0.1, 0.4, 1.0, 1.0)))
    return _t(Types.MARKER_ARRAY)(markers=markers)


def _or_nan(value: float | None) -> float:
    return _NAN if value is None else float(value)


def grasp_plan_msg(plan: GraspPlan, stamp: Any, frame_id: str) -> Any:
    """leafgrasp_msgs/GraspPlan: the whole plan (absent numbers NaN, absent strings empty, no leaf -1)."""
    g = plan.grasp
    leaves = [_t("leafgrasp_msgs/msg/LeafSummary")(
        id=leaf.id, score=leaf.score, centroid=_point(leaf.centroid_m), area_cm2=leaf.area_cm2, pixels=leaf.pixels,
        touches_border=leaf.touches_border, clutter=leaf.clutter, distance=leaf.distance,
        visibility=leaf.visibility) for leaf in plan.leaves]
    candidates = [_t("leafgrasp_msgs/msg/GraspCandidate")(
        u=int(c.pixel[0]), v=int(c.pixel[1]), geometric=c.geometric, cnn=_or_nan(c.cnn),
        confidence=_or_nan(c.confidence), weight=c.weight, score=c.score, rejected=c.rejected or "")
        for c in plan.candidates]
    timing = sorted(plan.timing_ms.items())
    return _t(Types.GRASP_PLAN)(
        header=_header(stamp, frame_id), scene_id=plan.scene, plan_id=plan.plan_id, cycle_id=plan.cycle_id or "",
        plant_id=plan.plant_id or "", status=plan.status, reason=plan.reason or "", error=plan.error or "",
        mode=plan.mode, decided_by=plan.decided_by or "", model_version=plan.model_version or "",
        vertical=plan.vertical or "", leaf_id=-1 if plan.leaf_id is None else plan.leaf_id, has_grasp=g is not None,
        grasp_pixel=np.array(g.pixel if g else (_NAN, _NAN), float),
        grasp_point=_point(g.point_m if g else (_NAN,) * 3), approach=_vector(g.approach if g else (_NAN,) * 3),
        leaf_axis_rad=g.leaf_axis_rad if g else _NAN, score=g.score if g else _NAN,
        score_geometric=g.scores.geometric if g else _NAN, score_cnn=_or_nan(g.scores.cnn if g else None),
        cnn_confidence=_or_nan(g.scores.cnn_confidence if g else None), cnn_weight=g.scores.cnn_weight if g else _NAN,
        leaves=leaves, pareto_front=np.array(plan.pareto_front, np.int32), candidates=candidates,
        timing_names=[k for k, _ in timing], timing_ms=np.array([v for _, v in timing], float))


def wire_message(key: str, schema: str, payload: bytes, stamp: Any, frame_id: str = "") -> Any:
    """leafgrasp_msgs/WireMessage: a LeafGrasp wire message kept byte for byte."""
    return _t(Types.WIRE_MESSAGE)(header=_header(stamp, frame_id), key=key, schema=schema,
                                  data=np.frombuffer(payload, np.uint8))
