"""The ROS 2 message types the bridge speaks: the Jazzy standard types and LeafGrasp's own
`leafgrasp_msgs` (the .msg files beside this module), with their RIHS01 type hashes and the
concatenated definitions MCAP's ``ros2msg`` schemas carry.

rosbags holds the standard definitions and computes CDR and the REP-2011 hashes; the tests check
both against independent code and the hashes ROS 2 Jazzy publishes.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any, Final

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

__all__ = [
    "CUSTOM_PACKAGE",
    "MSG_DIR",
    "ROS_DISTRO",
    "Types",
    "dds_type_name",
    "msgdef",
    "serialize",
    "deserialize",
    "type_hash",
    "typestore",
]

ROS_DISTRO: Final = "jazzy"
CUSTOM_PACKAGE: Final = "leafgrasp_msgs"
MSG_DIR: Final = Path(__file__).with_name("msg")


class Types:
    """Every type the bridge and the recorder use, by ROS name."""

    IMAGE = "sensor_msgs/msg/Image"
    CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
    JOINT_STATE = "sensor_msgs/msg/JointState"
    POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
    MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
    TF_MESSAGE = "tf2_msgs/msg/TFMessage"
    EMPTY = "std_msgs/msg/Empty"
    GRASP_PLAN = f"{CUSTOM_PACKAGE}/msg/GraspPlan"
    WIRE_MESSAGE = f"{CUSTOM_PACKAGE}/msg/WireMessage"


@cache
def typestore() -> Typestore:
    """Jazzy's standard types plus leafgrasp_msgs (built once per process)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    found: dict[str, Any] = {}
    for path in sorted(MSG_DIR.glob("*.msg")):
        found.update(get_types_from_msg(path.read_text(), f"{CUSTOM_PACKAGE}/msg/{path.stem}"))
    store.register(found)
    return store


@cache
def type_hash(ros_type: str) -> str:
    """``RIHS01_<64 hex>``: the REP-2011 hash of the type's description (what rmw_zenoh puts in keys)."""
    return str(typestore().hash_rihs01(ros_type))


@cache
def msgdef(ros_type: str) -> str:
    """The type's .msg text followed by every type it uses (``===…`` / ``MSG: pkg/Name`` blocks), as
    rosbag2 and MCAP's ``ros2msg`` schema encoding write it."""
    text, _md5 = typestore().generate_msgdef(ros_type, ros_version=2)
    return str(text)


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs::msg::dds_::Image_`` (the type chunk of an rmw_zenoh key)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def serialize(message: object, ros_type: str) -> bytes:
    """CDR, little-endian, with its 4-byte encapsulation header (``00 01 00 00``)."""
    return bytes(typestore().serialize_cdr(message, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    return typestore().deserialize_cdr(data, ros_type)
