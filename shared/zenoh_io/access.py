"""Who may do what on Zenoh: each service's grants, derived from the key space in `keys`, turned into
the router's access-control config (deny by default), and the user/password credentials it checks.

A grant names a key expression built by `shared.zenoh_io.keys` and a role (publish, subscribe,
serve, query, token, watch); `acl_config` expands each role into the Zenoh 1.x ACL messages and
flows it needs at the router (ingress: what the client sends; egress: what the router delivers to
it), so a service can do exactly what the table says and nothing else. Users are
``<service>@<gantry>`` for a gantry's services, ``trainer`` and ``operator`` (tools that e-stop and
listen) for the site; the router derives every rule from the user names in its dictionary, so a
new gantry needs new credentials only.

`generate_credentials` writes one 0600 JSON file per user (each in its own 0700 folder) and the
router's dictionary; `load_credentials` reads a service's file.
"""

from __future__ import annotations

import functools
import json
import os
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, Final

from shared.zenoh_io.keys import (
    ROOT,
    SiteTopic,
    Topic,
    alive_key,
    alive_pattern,
    claim_pattern,
    every_gantry,
    http_key,
    key_for,
    site_key,
)

__all__ = [
    "GANTRY_SERVICES",
    "OPERATOR",
    "OPS",
    "ROS2_BRIDGE",
    "CREDENTIALS_FILENAME",
    "ROUTER_DICTIONARY",
    "SITE_SERVICES",
    "TRAINER",
    "Grant",
    "Role",
    "ZenohCredentials",
    "acl_config",
    "credentials_path",
    "generate_credentials",
    "grants_for",
    "load_credentials",
    "parse_user",
    "permits",
    "read_dictionary",
    "user_for",
]

GANTRY_SERVICES: Final = ("perception", "grasp", "motion")
# Started beside a gantry only by `leafgrasp up --ros2-domain` (services.ros2_bridge): its own user, so
# that what it may do on the ROS 2 side never widens what it may do on LeafGrasp's keys.
ROS2_BRIDGE: Final = "ros2_bridge"
ROS2_DOMAIN_IDS: Final = range(233)  # ROS_DOMAIN_ID 0–232
TRAINER: Final = "trainer"
OPERATOR: Final = "operator"  # the site's tools: e-stop any gantry, listen to state and results
OPS: Final = "ops"  # the site's ops service: the operator's grants plus discovery of HTTP addresses
SITE_SERVICES: Final = (TRAINER, OPERATOR, OPS)
ROUTER_DICTIONARY: Final = "router/usrpwd.txt"


class Role(StrEnum):
    PUBLISH = "publish"  # put on the key
    SUBSCRIBE = "subscribe"  # receive puts on the key
    SERVE = "serve"  # a queryable: receive queries, reply
    QUERY = "query"  # get: send queries, receive replies
    TOKEN = "token"  # declare a liveliness token
    WATCH = "watch"  # follow liveliness tokens (subscriber and query)


# (ingress messages, egress messages) the router must let through for each role.
_ROLE_MESSAGES: Final[dict[Role, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    Role.PUBLISH: (("put", "delete"), ()),
    Role.SUBSCRIBE: (("declare_subscriber",), ("put", "delete")),
    Role.SERVE: (("declare_queryable", "reply"), ("query",)),
    Role.QUERY: (("query",), ("reply",)),
    Role.TOKEN: (("liveliness_token",), ()),
    Role.WATCH: (("declare_liveliness_subscriber", "liveliness_query"), ("liveliness_token", "reply")),
}


@dataclass(frozen=True, slots=True)
class Grant:
    role: Role
    key_expr: str


def _gantry_grants(service: str, gantry_id: str) -> list[Grant]:
    def k(topic: Topic) -> str:
        return key_for(gantry_id, topic)

    P, S, V, Q = Role.PUBLISH, Role.SUBSCRIBE, Role.SERVE, Role.QUERY
    table: dict[str, list[Grant]] = {
        "perception": [
            Grant(P, k(Topic.PERCEPTION_FRAME)),
            Grant(P, k(Topic.PERCEPTION_SCENE)),
            Grant(V, k(Topic.PERCEPTION_CAPTURE)),
            Grant(S, k(Topic.GRASP_PLAN)),
        ],
        "grasp": [
            Grant(S, k(Topic.PERCEPTION_SCENE)),
            Grant(S, k(Topic.MOTION_OUTCOME)),
            Grant(S, k(Topic.GRASP_SAMPLES_ACK)),
            Grant(S, site_key(SiteTopic.MODELS_GRASPCNN)),
            Grant(Q, site_key(SiteTopic.MODELS_GRASPCNN_LATEST)),
            Grant(V, k(Topic.GRASP_PLAN_REQUEST)),
            Grant(V, k(Topic.GRASP_SAMPLES)),
            Grant(V, k(Topic.GRASP_OUTCOME)),
            Grant(P, k(Topic.GRASP_PLAN)),
            Grant(P, k(Topic.GRASP_MODEL)),
        ],
        "motion": [
            Grant(S, k(Topic.MOTION_ESTOP)),
            Grant(P, k(Topic.MOTION_ESTOP_RESULT)),
            Grant(P, k(Topic.MOTION_STATE)),
            Grant(P, k(Topic.MOTION_OUTCOME)),
            # Before declaring anything: is another motion service alive under this gantry id, or
            # starting under it now? (its own claim staked first, then everyone's read: `gantry_claim`)
            Grant(Role.WATCH, alive_key(gantry_id, "motion")),
            Grant(Role.TOKEN, claim_pattern(gantry_id, "motion")),
            Grant(Role.WATCH, claim_pattern(gantry_id, "motion")),
            Grant(Q, k(Topic.PERCEPTION_CAPTURE)),
            Grant(Q, k(Topic.GRASP_PLAN_REQUEST)),
            Grant(Q, k(Topic.GRASP_OUTCOME)),
        ],
    }
    table[ROS2_BRIDGE] = [*(Grant(S, k(t)) for t in (Topic.PERCEPTION_FRAME, Topic.PERCEPTION_SCENE,
                                                        Topic.GRASP_PLAN, Topic.MOTION_STATE)),
                          Grant(P, k(Topic.MOTION_ESTOP)), *_ros2_grants(gantry_id)]
    if service not in table:
        raise ValueError(f"no Zenoh grants for gantry service {service!r} (known: {', '.join(table)})")
    return [*table[service], Grant(Role.TOKEN, alive_key(gantry_id, service)),
            Grant(Role.SERVE, http_key(gantry_id, service))]


def _in_every_ros2_domain(*grants: tuple[Role, str]) -> list[Grant]:
    """`grants` with ``{domain}`` in their key expressions, for every ROS 2 domain id (rmw_zenoh's keys
    start with it, and a key expression cannot say "a number")."""
    return [Grant(role, pattern.format(domain=d)) for d in ROS2_DOMAIN_IDS for role, pattern in grants]


def _ros2_grants(gantry_id: str) -> list[Grant]:
    """The ROS 2 side of a gantry's bridge: its topics under the gantry's namespace and ``/tf``, the
    e-stop it subscribes to, and its liveliness tokens. Nothing under ``leafgrasp/``."""
    return _in_every_ros2_domain((Role.PUBLISH, f"{{domain}}/{gantry_id}/**"), (Role.PUBLISH, "{domain}/tf/**"),
                                 (Role.SUBSCRIBE, f"{{domain}}/{gantry_id}/estop/**"),
                                 (Role.TOKEN, "@ros2_lv/{domain}/**"))


def _ros2_tool_grants() -> list[Grant]:
    """What a ROS 2 tool (`ros2 topic echo`, RViz, Foxglove on rmw_zenoh) connected with the operator's
    credentials may do: receive every domain's topics, publish a gantry's e-stop, and take part in the
    ROS graph (its own tokens, everyone's)."""
    return _in_every_ros2_domain((Role.SUBSCRIBE, "{domain}/**"), (Role.PUBLISH, "{domain}/*/estop/**"),
                                 (Role.TOKEN, "@ros2_lv/{domain}/**"), (Role.WATCH, "@ros2_lv/{domain}/**"))


def _site_grants(service: str) -> list[Grant]:
    P, S, V, Q, W = Role.PUBLISH, Role.SUBSCRIBE, Role.SERVE, Role.QUERY, Role.WATCH
    if service == TRAINER:
        return [
            Grant(P, site_key(SiteTopic.MODELS_GRASPCNN)),
            Grant(V, site_key(SiteTopic.MODELS_GRASPCNN_LATEST)),
            Grant(W, alive_pattern(service="grasp")),
            Grant(S, every_gantry(Topic.GRASP_MODEL)),
            Grant(Q, every_gantry(Topic.GRASP_SAMPLES)),
            Grant(P, every_gantry(Topic.GRASP_SAMPLES_ACK)),
            Grant(V, http_key(None, TRAINER)),
        ]
    if service in (OPERATOR, OPS):
        listens = (Topic.MOTION_STATE, Topic.MOTION_OUTCOME, Topic.MOTION_ESTOP_RESULT, Topic.GRASP_PLAN,
                   Topic.GRASP_MODEL, Topic.PERCEPTION_SCENE, Topic.PERCEPTION_FRAME)
        grants = [
            Grant(P, every_gantry(Topic.MOTION_ESTOP)),
            *(Grant(S, every_gantry(t)) for t in listens),
            Grant(S, site_key(SiteTopic.MODELS_GRASPCNN)),
            Grant(W, alive_pattern()),
        ]
        if service == OPERATOR:  # ROS 2 tools (rmw_zenoh) connect as the operator: see, e-stop
            grants += _ros2_tool_grants()
        if service == OPS:  # finds every service's HTTP address, answers with its own
            grants += [Grant(Q, f"{ROOT}/*/*/http"), Grant(V, http_key(None, OPS))]
        return grants
    raise ValueError(f"no Zenoh grants for site service {service!r} (known: {', '.join(SITE_SERVICES)})")


def grants_for(service: str, gantry_id: str | None = None) -> list[Grant]:
    """What `service` (of `gantry_id`; None for the site's trainer and operator) may do on Zenoh."""
    if gantry_id is None:
        return _site_grants(service)
    return _gantry_grants(service, gantry_id)


@functools.lru_cache(maxsize=1024)
def permits(service: str, gantry_id: str | None, role: Role, key_expr: str) -> bool:
    """Whether `service`'s grants cover `role` on `key_expr` (a key or a pattern inside a grant's).

    `ZenohNode` asks before each declaration, so code that reaches for a key the table does not
    grant fails at once, by name, instead of being silently dropped by the router."""
    import zenoh  # here: the table itself needs no Zenoh

    wanted = zenoh.KeyExpr(key_expr)
    return any(g.role == role and zenoh.KeyExpr(g.key_expr).includes(wanted) for g in grants_for(service, gantry_id))


def user_for(service: str, gantry_id: str | None = None) -> str:
    """The Zenoh user name of a service: ``grasp@g1``; ``trainer``, ``operator`` for the site."""
    if gantry_id is None:
        if service not in SITE_SERVICES:
            raise ValueError(f"{service!r} is a gantry service: it needs a gantry id")
        return service
    key_for(gantry_id, "x")  # validates the id as a key chunk
    if service not in (*GANTRY_SERVICES, ROS2_BRIDGE):
        raise ValueError(f"{service!r} is not a gantry service ({', '.join((*GANTRY_SERVICES, ROS2_BRIDGE))})")
    return f"{service}@{gantry_id}"


def parse_user(user: str) -> tuple[str, str | None]:
    """``(service, gantry_id)`` of a user name made by `user_for`; ValueError for any other."""
    service, at, gantry = user.partition("@")
    if not at:
        if service not in SITE_SERVICES:
            raise ValueError(f"not a LeafGrasp Zenoh user: {user!r}")
        return service, None
    user_for(service, gantry)  # validates both parts
    return service, gantry


def acl_config(users: Iterable[str]) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, each user its grants only."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user in sorted(set(users)):
        service, gantry = parse_user(user)
        by_flow: dict[tuple[str, tuple[str, ...]], list[str]] = {}
        for grant in grants_for(service, gantry):
            ingress, egress = _ROLE_MESSAGES[grant.role]
            for flow, messages in (("ingress", ingress), ("egress", egress)):
                if messages:
                    by_flow.setdefault((flow, messages), []).append(grant.key_expr)
        rule_ids = []
        for n, ((flow, messages), key_exprs) in enumerate(sorted(by_flow.items())):
            rule_id = f"{user} {n}"
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
                          "key_exprs": sorted(set(key_exprs))})
            rule_ids.append(rule_id)
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": f"{user} policy", "rules": rule_ids, "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True, slots=True)
class ZenohCredentials:
    user: str
    password: str

    def __repr__(self) -> str:  # never print the password
        return f"ZenohCredentials(user={self.user!r})"


CREDENTIALS_FILENAME: Final = "zenoh.json"


def credentials_path(directory: Path, user: str) -> Path:
    """``<directory>/<user>/zenoh.json``: one folder per user, so that a container mounts its own only."""
    return directory / user / CREDENTIALS_FILENAME


def _write_private(path: Path, text: str) -> None:
    # Created 0600 from the start (O_EXCL after unlinking), never readable by others, not even briefly.
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def generate_credentials(directory: Path, gantry_ids: Sequence[str], *,
                         ros2_bridges: bool = False) -> dict[str, ZenohCredentials]:
    """Fresh passwords for every service of `gantry_ids` (and each gantry's ROS 2 bridge when
    `ros2_bridges`), the trainer and the operator.

    Writes ``<directory>/<user>/zenoh.json`` per user and the router's ``router/usrpwd.txt``, all 0600
    in 0700 directories; returns the credentials by user. Called at each stack start, so a
    restart rotates every password.
    """
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    services = (*GANTRY_SERVICES, ROS2_BRIDGE) if ros2_bridges else GANTRY_SERVICES
    users = [user_for(s, g) for g in gantry_ids for s in services] + [user_for(s) for s in SITE_SERVICES]
    creds = {u: ZenohCredentials(u, secrets.token_urlsafe(24)) for u in users}
    for user, c in creds.items():
        _write_private(credentials_path(directory, user), json.dumps({"user": c.user, "password": c.password}))
    _write_private(directory / ROUTER_DICTIONARY, "".join(f"{c.user}:{c.password}\n" for c in creds.values()))
    return creds


def load_credentials(path: Path) -> ZenohCredentials:
    """A service's credentials file; ValueError if it is malformed or readable by others."""
    mode = path.stat().st_mode & 0o077
    if mode:
        raise ValueError(f"zenoh credentials {path} are readable by group or others (mode {oct(mode)}): chmod 600")
    try:
        obj = json.loads(path.read_text())
        return ZenohCredentials(str(obj["user"]), str(obj["password"]))
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"zenoh credentials {path} are not {{\"user\", \"password\"}} JSON: {exc}") from exc


def read_dictionary(path: Path) -> Mapping[str, str]:
    """The router's ``user:password`` dictionary as a mapping."""
    entries: dict[str, str] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            user, sep, password = line.partition(":")
            if not sep:
                raise ValueError(f"{path}: a line is not user:password")
            entries[user] = password
    return entries
