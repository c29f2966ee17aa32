"""rmw_zenoh_cpp's conventions on the wire, as pure functions: data keys, liveliness tokens, GIDs and
the per-sample attachment (ros2/rmw_zenoh: ``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``rmw_publisher_data.cpp``, ``qos.cpp``; Jazzy and later, zenoh 1.x).

- Data key: ``<domain>/<topic without its leading and trailing '/'>/<pkg>::msg::dds_::<Name>_/RIHS01_<hex>``.
- Liveliness token: ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>``
  and, for a publisher or subscription, ``/<topic>/<dds type>/<type hash>/<qos>``; names are mangled
  ('/' → '%'), so the root namespace and enclave read ``%``. A node's entity id is its node id.
- QoS: ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
  liveliness,lease_s,lease_ns``, each field empty where it equals rmw_zenoh's default (reliable,
  volatile, keep-last 42, infinite durations, automatic liveliness).
- GID: the 16 bytes of XXH3-128 of the entity's liveliness key, low 64 bits first, each little-endian.
- Attachment (zenoh-ext serializer): int64 sequence number (from 1), int64 source timestamp (ns since
  the epoch), the GID as a length-prefixed sequence (LEB128 length 16): 33 bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Final

import xxhash

from services.ros2_bridge.ros_types import dds_type_name

__all__ = [
    "ADMIN_SPACE",
    "ATTACHMENT_BYTES",
    "Qos",
    "attachment",
    "data_key",
    "entity_token",
    "gid_of",
    "mangle",
    "node_token",
    "parse_attachment",
]

ADMIN_SPACE: Final = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_BYTES: Final = _ATTACHMENT.size  # 33
_GID_BYTES = 16

# rmw_qos_*_policy_e values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
_DEFAULT_DEPTH = 42


@dataclass(frozen=True)
class Qos:
    """The QoS a bridge endpoint declares (default: ROS 2's reliable, volatile, keep-last 10)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        def field(value: int, default: int) -> str:
            return "" if value == default else str(value)

        # Durations are always the infinite defaults here: their six fields stay empty.
        return (f"{field(self.reliability, RELIABLE)}:{field(self.durability, VOLATILE)}:"
                f"{field(self.history, KEEP_LAST)},{field(self.depth, _DEFAULT_DEPTH)}:,:,:,,")


def mangle(name: str) -> str:
    """A ROS name as one key chunk: every '/' becomes '%' (the root namespace "/" is "%")."""
    return name.replace("/", "%")


def _check_domain(domain: int) -> int:
    if not 0 <= domain <= 232:  # ROS 2's domain id range
        raise ValueError(f"a ROS 2 domain id is 0..232, got {domain}")
    return domain


def data_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The key a ROS 2 publisher of `ros_type` on `topic` puts its samples on."""
    stripped = topic.strip("/")
    if not stripped or "//" in stripped or any(c in stripped for c in "*$?#"):
        raise ValueError(f"not a ROS 2 topic name: {topic!r}")
    return f"{_check_domain(domain)}/{stripped}/{dds_type_name(ros_type)}/{type_hash}"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/") -> str:
    return "/".join((ADMIN_SPACE, str(_check_domain(domain)), zid, str(node_id), str(node_id), NODE,
                     mangle(enclave), mangle(namespace), mangle(node)))


def entity_token(
    domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node: str,
    topic: str, ros_type: str, type_hash: str, qos: Qos, enclave: str = "/",
) -> str:
    """The liveliness key of a publisher (`kind` "MP") or subscription ("MS") of a node."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise ValueError(f"entity kind must be {PUBLISHER!r} or {SUBSCRIPTION!r}, got {kind!r}")
    return "/".join((ADMIN_SPACE, str(_check_domain(domain)), zid, str(node_id), str(entity_id), kind,
                     mangle(enclave), mangle(namespace), mangle(node), mangle(topic), dds_type_name(ros_type),
                     type_hash, qos.keyexpr()))


def gid_of(liveliness_key: str) -> bytes:
    """The entity's 16-byte GID, as rmw_zenoh derives it from the token's key."""
    return xxhash.xxh3_128_intdigest(liveliness_key.encode()).to_bytes(_GID_BYTES, "little")


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh expects on every sample (it drops samples without them)."""
    if len(gid) != _GID_BYTES:
        raise ValueError(f"a GID has {_GID_BYTES} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, _GID_BYTES, gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, gid) of an attachment; ValueError when malformed."""
    if len(data) != ATTACHMENT_BYTES:
        raise ValueError(f"an rmw_zenoh attachment has {ATTACHMENT_BYTES} bytes, got {len(data)}")
    seq, stamp, length, gid = _ATTACHMENT.unpack(data)
    if length != _GID_BYTES:
        raise ValueError(f"attachment gid length {length}, expected {_GID_BYTES}")
    return seq, stamp, gid
