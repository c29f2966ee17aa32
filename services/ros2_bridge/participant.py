"""One ROS 2 node on a Zenoh session, as rmw_zenoh_cpp would show it: the node's liveliness token, its
publishers (data key, token, GID, sequence numbers, the 33-byte attachment on every put) and its
subscriptions' tokens.

Puts may come from worker threads (big images are serialised off the event loop): each publisher
numbers its samples under a lock.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from dataclasses import dataclass, field

import zenoh

from services.ros2_bridge import rmw
from services.ros2_bridge.ros_types import type_hash

__all__ = ["RosEndpoint", "RosParticipant", "RosPublisher"]

log = logging.getLogger(__name__)


@dataclass
class RosEndpoint:
    topic: str
    ros_type: str
    key: str
    token_key: str
    gid: bytes
    token: zenoh.LivelinessToken | None = field(default=None, repr=False)

    def close(self) -> None:
        if self.token is not None:
            try:
                self.token.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError as exc:  # the session is already closing
                log.debug("token %s: %s", self.token_key, exc)
            self.token = None


class RosPublisher(RosEndpoint):
    """Puts CDR payloads on the topic's data key with rmw_zenoh's attachment.

    Session puts, not a declared Zenoh publisher: behind the site's access-controlled router
    (eclipse-zenoh 1.10.2) a declared publisher's samples never reached a permitted subscriber while
    the same session's plain puts on the same key did; ROS nodes find the publisher by its token."""

    def __init__(self, endpoint: RosEndpoint, session: zenoh.Session) -> None:
        super().__init__(endpoint.topic, endpoint.ros_type, endpoint.key, endpoint.token_key, endpoint.gid,
                         endpoint.token)
        self._session = session
        self._lock = threading.Lock()
        self._next_seq = 1  # rmw_zenoh numbers a publisher's samples from 1
        self.published = 0
        self.published_bytes = 0

    def put(self, cdr: bytes) -> int:
        """Publish one CDR-encoded message; returns its sequence number. Blocking only as long as
        Zenoh takes to hand the bytes over (a worker thread for large messages)."""
        with self._lock:
            seq, self._next_seq = self._next_seq, self._next_seq + 1
            # rmw_zenoh's default QoS: reliable (the session's default), congestion control DROP.
            self._session.put(self.key, cdr, attachment=rmw.attachment(seq, time.time_ns(), self.gid),
                              congestion_control=zenoh.CongestionControl.DROP)
            self.published += 1
            self.published_bytes += len(cdr)
        return seq



class RosParticipant:
    """A ROS 2 node `namespace`/`node` in `domain`, living on `session` (whose zid names it)."""

    def __init__(self, session: zenoh.Session, *, domain: int, namespace: str, node: str,
                 qos: rmw.Qos | None = None) -> None:
        self.session = session
        self.domain = domain
        self.namespace = namespace
        self.node = node
        self.qos = qos or rmw.Qos()
        self.zid = str(session.zid())
        self._ids = itertools.count()
        self.node_id = next(self._ids)
        self.node_token_key = rmw.node_token(domain, self.zid, self.node_id, namespace, node)
        self._node_token: zenoh.LivelinessToken | None = session.liveliness().declare_token(self.node_token_key)
        self.publishers: dict[str, RosPublisher] = {}
        self.subscriptions: dict[str, RosEndpoint] = {}

    def _endpoint(self, kind: str, topic: str, ros_type: str) -> RosEndpoint:
        digest = type_hash(ros_type)
        token_key = rmw.entity_token(self.domain, self.zid, self.node_id, next(self._ids), kind, self.namespace,
                                     self.node, topic, ros_type, digest, self.qos)
        return RosEndpoint(topic, ros_type, rmw.data_key(self.domain, topic, ros_type, digest), token_key,
                           rmw.gid_of(token_key))

    def publisher(self, topic: str, ros_type: str) -> RosPublisher:
        """Declare a publisher (data key first, then its token: a node that sees the token finds data)."""
        endpoint = self._endpoint(rmw.PUBLISHER, topic, ros_type)
        endpoint.token = self.session.liveliness().declare_token(endpoint.token_key)
        pub = RosPublisher(endpoint, self.session)
        self.publishers[topic] = pub
        return pub

    def subscription(self, topic: str, ros_type: str) -> RosEndpoint:
        """Announce a subscription (its token); the caller subscribes to the returned data key."""
        endpoint = self._endpoint(rmw.SUBSCRIPTION, topic, ros_type)
        endpoint.token = self.session.liveliness().declare_token(endpoint.token_key)
        self.subscriptions[topic] = endpoint
        return endpoint

    def close(self) -> None:
        for endpoint in [*self.publishers.values(), *self.subscriptions.values()]:
            endpoint.close()
        self.publishers.clear()
        self.subscriptions.clear()
        if self._node_token is not None:
            try:
                self._node_token.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError as exc:
                log.debug("node token: %s", exc)
            self._node_token = None
