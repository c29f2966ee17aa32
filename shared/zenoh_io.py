"""Zenoh (eclipse-zenoh 1.10) on LeafGrasp's terms: configs, the key space, and asyncio bridges.

Zenoh delivers samples and queries on its own threads; nothing here blocks those threads: they
hand over to the asyncio loop with ``loop.call_soon_threadsafe`` (subscribers) or
``asyncio.run_coroutine_threadsafe`` (queryables, whose async handler replies from the loop).
Blocking calls (``zenoh.open``, ``get``) run in worker threads.

Error replies carry ``{"code", "message"}`` JSON, so a `LeafGraspError` raised by a queryable's
handler is raised again, same class, by `QueryReply.raise_for_error` / `get_one` on the caller.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from types import TracebackType
from typing import Any, Final, Self

import zenoh

from shared.errors import DependencyUnavailable, LeafGraspError

__all__ = [
    "connect_until_available",
    "ROOT",
    "SITE",
    "AsyncQueryable",
    "AsyncSubscriber",
    "Discovery",
    "QueryAnswer",
    "QueryHandler",
    "QueryReply",
    "QueryRequest",
    "SiteTopic",
    "Topic",
    "alive_key",
    "alive_keys",
    "alive_pattern",
    "client_config",
    "close_session",
    "declare_alive",
    "declare_queryable",
    "error_from_payload",
    "get",
    "get_one",
    "key_for",
    "open_session",
    "open_session_async",
    "parse_alive_key",
    "router_config",
    "site_key",
]

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Configs (the ones PLATFORM.md found to work here)


def _endpoints(endpoint: str | list[str]) -> list[str]:
    eps = [endpoint] if isinstance(endpoint, str) else list(endpoint)
    if not eps or not all(isinstance(e, str) and "/" in e for e in eps):
        raise ValueError(f"zenoh endpoints look like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return eps


SHM_POOL_BYTES = 48 * 1024 * 1024


def client_config(endpoint: str | list[str], *, connect_timeout_ms: int = -1) -> zenoh.Config:
    """A client session config connected to the router at `endpoint`.

    ``connect_timeout_ms=-1`` makes `zenoh.open` wait for the router instead of failing at once
    (compose and ``leafgrasp up`` start services and router together); give a finite timeout
    where failing fast is better (CLI tools). After a loss the session reconnects by itself
    (retry 100 ms doubling to 500 ms) and re-declares its subscribers, queryables and tokens.
    """
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(_endpoints(endpoint)))
    cfg.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    cfg.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    # Large puts travel through this process's shared-memory pool when a buffer is free. At the
    # default 16 MiB only one 10.9 MB scene fits: while a receiver still holds the last one the next
    # falls back to the socket (3 → 17 ms). Four scenes' worth; pages are only touched when used.
    cfg.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(SHM_POOL_BYTES))
    return cfg


def router_config(listen_endpoint: str | list[str]) -> zenoh.Config:
    """A router-mode config listening on `listen_endpoint`; no scouting, no gossip."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps(_endpoints(listen_endpoint)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


def _describe(config: zenoh.Config) -> str:
    try:
        mode = config.get_json("mode")
        where = config.get_json("listen/endpoints" if mode == "router" else "connect/endpoints")
        return f"{mode} {where}"
    except zenoh.ZError:
        return "zenoh session"


def open_session(
    config: zenoh.Config, *, attempts: int = 5, retry_delay_s: float = 0.5, max_delay_s: float = 5.0
) -> zenoh.Session:
    """Open a session, retrying `attempts` times with doubling delays; DependencyUnavailable after.

    Blocking: call it from a thread (`open_session_async`) in async code. With a client config
    whose connect timeout is -1 an attempt lasts until the router is up.
    """
    what = _describe(config)
    delay = retry_delay_s
    for attempt in range(1, attempts + 1):
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            if attempt >= attempts:
                raise DependencyUnavailable(
                    f"could not open {what} after {attempts} attempts: {exc}"
                ) from exc
            log.warning(
                "opening %s failed (attempt %d/%d): %s; retrying in %.1f s",
                what,
                attempt,
                attempts,
                exc,
                delay,
            )
            time.sleep(delay)
            delay = min(delay * 2, max_delay_s)
        else:
            log.info("zenoh session %s open (%s)", session.zid(), what)
            return session
    raise DependencyUnavailable(f"could not open {what}: no attempts allowed ({attempts})")


async def open_session_async(config: zenoh.Config, **kwargs: Any) -> zenoh.Session:
    """`open_session` in a worker thread, so that the event loop keeps running meanwhile."""
    return await asyncio.to_thread(open_session, config, **kwargs)


# --------------------------------------------------------------------------------------------
# Key space (DESIGN.md "Zenoh key space")

ROOT: Final = "leafgrasp"
SITE: Final = "site"
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_\-.]+$")
_GANTRY_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")



async def close_session(session: zenoh.Session | None, token: zenoh.LivelinessToken | None = None) -> None:
    """Withdraw a service's liveliness token, then close its session off the event loop.

    Undeclaring first tells the site at once that the service left; a router that is already
    gone must not stop the shutdown.
    """
    if token is not None:
        with contextlib.suppress(zenoh.ZError):
            token.undeclare()  # type: ignore[no-untyped-call]
    if session is not None:
        await asyncio.to_thread(session.close)  # type: ignore[arg-type]


async def connect_until_available(endpoint: str | list[str], *, max_delay_s: float = 2.0) -> zenoh.Session:
    """Open a client session, retrying with backoff until the router answers (or the task is cancelled).

    Services start before (or survive without) the router: they report not-ready meanwhile and
    connect as soon as it appears, logging the first failure and every 30th after it.
    """
    config = client_config(endpoint, connect_timeout_ms=1000)
    delay, tries = 0.2, 0
    while True:
        try:
            return await asyncio.to_thread(open_session, config, attempts=1)
        except DependencyUnavailable as exc:
            tries += 1
            if tries == 1 or tries % 30 == 0:
                log.warning("zenoh router %s not reachable yet (%d tries): %s", endpoint, tries, exc.message)
            await asyncio.sleep(delay)
            delay = min(delay * 2, max_delay_s)

class Topic(StrEnum):
    """Per-gantry keys, relative to ``leafgrasp/<gantry_id>/``."""

    PERCEPTION_FRAME = "perception/frame"
    PERCEPTION_SCENE = "perception/scene"
    PERCEPTION_CAPTURE = "perception/capture"
    GRASP_PLAN = "grasp/plan"
    GRASP_SAMPLES = "grasp/samples"
    GRASP_MODEL = "grasp/model"
    MOTION_STATE = "motion/state"
    MOTION_OUTCOME = "motion/outcome"
    MOTION_ESTOP = "motion/estop"


class SiteTopic(StrEnum):
    """Site-wide keys, relative to ``leafgrasp/site/``."""

    MODELS_GRASPCNN = "models/graspcnn"
    MODELS_GRASPCNN_LATEST = "models/graspcnn/latest"


def _check_path(path: str) -> str:
    chunks = path.split("/")
    if not path or not all(_CHUNK_RE.match(c) for c in chunks):
        raise ValueError(f"key path must be '/'-separated plain chunks (no wildcards), got {path!r}")
    return path


def _check_gantry(gantry_id: str) -> str:
    if not _GANTRY_RE.match(gantry_id) or gantry_id == SITE:
        raise ValueError(f"gantry id must be a plain key chunk other than 'site', got {gantry_id!r}")
    return gantry_id


def key_for(gantry_id: str, topic: str) -> str:
    """``leafgrasp/<gantry_id>/<topic>``, e.g. ``key_for("g1", Topic.PERCEPTION_SCENE)``."""
    return f"{ROOT}/{_check_gantry(gantry_id)}/{_check_path(str(topic))}"


def site_key(topic: str) -> str:
    """``leafgrasp/site/<topic>``, e.g. ``site_key(SiteTopic.MODELS_GRASPCNN)``."""
    return f"{ROOT}/{SITE}/{_check_path(str(topic))}"


def alive_key(gantry_id: str, service: str) -> str:
    """The liveliness token key of one service: ``leafgrasp/<g>/alive/<service>``."""
    return key_for(gantry_id, f"alive/{_check_path(service)}")


def alive_pattern(gantry_id: str | None = None) -> str:
    """Liveliness tokens of one gantry's services, or of every gantry's when `gantry_id` is None."""
    return f"{ROOT}/{'*' if gantry_id is None else _check_gantry(gantry_id)}/alive/*"


def parse_alive_key(key: str) -> tuple[str, str]:
    """``(gantry_id, service)`` of a liveliness key; ValueError for any other key."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[1], parts[3]


def _has_wildcard(key: str) -> bool:
    return "*" in key or "$" in key


# --------------------------------------------------------------------------------------------
# Subscriber → asyncio.Queue


class _Closed:
    """Queue sentinel: the subscriber was closed."""


_CLOSED: Final = _Closed()


class AsyncSubscriber:
    """A Zenoh subscriber whose samples arrive on an asyncio queue of `maxsize`.

    When the consumer falls behind, the oldest sample is dropped (counted in `dropped`): a
    stale frame is worth less than a fresh one, and the Zenoh thread must never wait. Create it
    inside the event loop that consumes it; close it there (or use ``async with``) to undeclare:
    a subscriber with a Python callback otherwise runs on in the background.
    With ``liveliness=True`` it follows liveliness tokens (PUT = appeared, DELETE = gone).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        *,
        maxsize: int = 64,
        liveliness: bool = False,
        history: bool = False,
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be at least 1, got {maxsize}")
        self.key_expr = key_expr
        self.dropped = 0
        self.received = 0
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[zenoh.Sample | _Closed] = asyncio.Queue(maxsize)
        self._closed = False
        if liveliness:
            self._sub: zenoh.Subscriber[None] = session.liveliness().declare_subscriber(
                key_expr, self._on_sample, history=history
            )
        else:
            self._sub = session.declare_subscriber(key_expr, self._on_sample)

    # Zenoh thread: hand over and return.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # RuntimeError: the loop is closed, this subscriber is being torn down.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._push, sample)

    # Loop thread from here on.
    def _push(self, item: zenoh.Sample | _Closed) -> None:
        if self._closed and not isinstance(item, _Closed):
            return
        if self._queue.full():
            self._queue.get_nowait()
            if not isinstance(item, _Closed):
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 100 == 0:
                    log.warning("subscriber %s is behind: %d samples dropped", self.key_expr, self.dropped)
        self._queue.put_nowait(item)
        if not isinstance(item, _Closed):
            self.received += 1

    def qsize(self) -> int:
        return self._queue.qsize()

    async def recv(self, timeout_s: float | None = None) -> zenoh.Sample:
        """The next sample; TimeoutError after `timeout_s`; DependencyUnavailable once closed."""
        if self._closed and self._queue.empty():
            raise DependencyUnavailable(f"subscriber on {self.key_expr} is closed")
        async with asyncio.timeout(timeout_s):
            item = await self._queue.get()
        if isinstance(item, _Closed):
            self._push(item)  # wake the next waiter too
            raise DependencyUnavailable(f"subscriber on {self.key_expr} is closed")
        return item

    def __aiter__(self) -> AsyncIterator[zenoh.Sample]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[zenoh.Sample]:
        while True:
            try:
                yield await self.recv()
            except DependencyUnavailable:
                return

    def close(self) -> None:
        """Undeclare (idempotent); waiting `recv` calls end with DependencyUnavailable."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub lacks "-> None"
        self._push(_CLOSED)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Queries


@dataclass(frozen=True, slots=True)
class QueryReply:
    """One reply to a `get`: a sample (``ok``) or an error reply."""

    ok: bool
    key_expr: str | None
    payload: bytes
    attachment: bytes | None = None

    @classmethod
    def from_zenoh(cls, reply: zenoh.Reply) -> QueryReply:
        sample = reply.ok
        if sample is not None:
            att = sample.attachment
            return cls(True, str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes() if att else None)
        err = reply.err
        return cls(False, None, err.payload.to_bytes() if err is not None else b"")

    def raise_for_error(self) -> None:
        """Raise the error this reply carries (as its LeafGraspError subclass); no-op when ok."""
        if not self.ok:
            raise error_from_payload(self.payload)


def _error_classes() -> dict[str, type[LeafGraspError]]:
    found: dict[str, type[LeafGraspError]] = {}
    todo: list[type[LeafGraspError]] = [LeafGraspError]
    while todo:
        cls = todo.pop()
        found.setdefault(cls.code, cls)
        todo.extend(cls.__subclasses__())
    return found


def _error_payload(exc: LeafGraspError) -> bytes:
    return json.dumps({"code": exc.code, "message": exc.message}).encode()


def error_from_payload(payload: bytes) -> LeafGraspError:
    """The LeafGraspError an error reply describes (``{"code", "message"}`` JSON, else text)."""
    try:
        obj = json.loads(payload)
        code, message = str(obj["code"]), str(obj["message"])
    except (ValueError, TypeError, KeyError):
        return DependencyUnavailable(f"error reply: {payload[:200].decode('utf-8', 'replace')}")
    cls = _error_classes().get(code, LeafGraspError)
    return cls(message, code=code)


def _parameters(params: zenoh.Parameters) -> dict[str, str]:
    # The stub types Parameters.__iter__ as returning a list; call it directly to satisfy mypy.
    return dict(params.__iter__())


def _selector(key_expr: str, parameters: Mapping[str, str] | None) -> zenoh.Selector | str:
    if not parameters:
        return key_expr
    # Zenoh 1.x separates selector parameters with ';' (not '&'); let it do the encoding.
    return zenoh.Selector(key_expr, dict(parameters))


async def get(
    session: zenoh.Session,
    key_expr: str,
    payload: bytes | None = None,
    *,
    timeout_s: float = 2.0,
    parameters: Mapping[str, str] | None = None,
    attachment: bytes | None = None,
) -> list[QueryReply]:
    """Query `key_expr` and collect every reply within `timeout_s` (blocking part in a thread)."""
    selector = _selector(key_expr, parameters)

    def run() -> list[QueryReply]:
        replies = session.get(selector, payload=payload, attachment=attachment, timeout=timeout_s)
        return [QueryReply.from_zenoh(r) for r in replies]

    return await asyncio.to_thread(run)


async def get_one(
    session: zenoh.Session,
    key_expr: str,
    payload: bytes | None = None,
    *,
    timeout_s: float = 2.0,
    parameters: Mapping[str, str] | None = None,
    attachment: bytes | None = None,
) -> QueryReply:
    """The first successful reply; the replier's error if it sent one; DependencyUnavailable if none."""
    replies = await get(
        session, key_expr, payload, timeout_s=timeout_s, parameters=parameters, attachment=attachment
    )
    for reply in replies:
        if reply.ok:
            return reply
    for reply in replies:
        reply.raise_for_error()
    raise DependencyUnavailable(f"no reply to {key_expr} within {timeout_s:g} s")


@dataclass(frozen=True, slots=True)
class QueryRequest:
    """What a queryable's handler gets: the query, copied out of Zenoh's object."""

    key_expr: str
    parameters: dict[str, str]
    payload: bytes | None
    attachment: bytes | None


@dataclass(frozen=True, slots=True)
class QueryAnswer:
    """A reply with more than a payload: its own key (for wildcard queryables), an attachment."""

    payload: bytes
    key_expr: str | None = None
    attachment: bytes | None = None


QueryHandler = Callable[[QueryRequest], Awaitable[bytes | QueryAnswer | None]]


class AsyncQueryable:
    """A Zenoh queryable whose async handler runs on the event loop and replies from there.

    The handler returns the reply payload (or a `QueryAnswer`, or None for no reply); a
    LeafGraspError it raises becomes an error reply with its code, anything else an
    ``internal_error`` reply (logged). The Zenoh thread only schedules the handler.
    """

    def __init__(
        self, session: zenoh.Session, key_expr: str, handler: QueryHandler, *, complete: bool = False
    ):
        self.key_expr = key_expr
        self.served = 0
        self._handler = handler
        self._loop = asyncio.get_running_loop()
        self._tasks: set[asyncio.Task[None]] = set()  # touched on the loop thread only
        self._closed = False
        self._queryable: zenoh.Queryable[None] = session.declare_queryable(
            key_expr, self._on_query, complete=complete
        )

    # Zenoh thread: schedule, never wait.
    def _on_query(self, query: zenoh.Query) -> None:
        coro = self._serve(query)
        try:
            asyncio.run_coroutine_threadsafe(coro, self._loop)
        except RuntimeError:  # loop closed
            coro.close()
            self._refuse(query)

    def _refuse(self, query: zenoh.Query) -> None:
        with contextlib.suppress(zenoh.ZError):
            query.reply_err(_error_payload(DependencyUnavailable(f"{self.key_expr} is shutting down")))
            query.drop()  # type: ignore[no-untyped-call]

    def _reply_key(self, query: zenoh.Query) -> str:
        if not _has_wildcard(self.key_expr):
            return self.key_expr
        asked = str(query.key_expr)
        if _has_wildcard(asked):
            raise LeafGraspError(
                f"{self.key_expr} cannot pick a reply key for the wildcard query {asked}: "
                "the handler must return a QueryAnswer with key_expr"
            )
        return asked

    async def _serve(self, query: zenoh.Query) -> None:
        if self._closed:
            self._refuse(query)
            return
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            qp = query.payload
            qa = query.attachment
            request = QueryRequest(
                key_expr=str(query.key_expr),
                parameters=_parameters(query.parameters),
                payload=qp.to_bytes() if qp is not None else None,
                attachment=qa.to_bytes() if qa is not None else None,
            )
            try:
                answer = await self._handler(request)
                if answer is None:
                    return
                if not isinstance(answer, QueryAnswer):
                    answer = QueryAnswer(answer)
                key = answer.key_expr or self._reply_key(query)
            except LeafGraspError as exc:
                log.info("query %s answered with %s: %s", request.key_expr, exc.code, exc.message)
                query.reply_err(_error_payload(exc), encoding="application/json")
                return
            except Exception as exc:
                log.exception("query handler for %s failed", self.key_expr)
                internal = LeafGraspError(f"{type(exc).__name__} while answering {self.key_expr}")
                query.reply_err(_error_payload(internal), encoding="application/json")
                return
            query.reply(key, answer.payload, attachment=answer.attachment)
            self.served += 1
        except zenoh.ZError as exc:
            # Typically the querier gave up (timeout) or the session closed.
            log.warning("reply on %s could not be sent: %s", self.key_expr, exc)
        finally:
            if task is not None:
                self._tasks.discard(task)
            # Finalises the query: without it the querier waits for its timeout.
            with contextlib.suppress(zenoh.ZError):
                query.drop()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        """Undeclare and cancel handlers still running (their queries get no reply); call on the loop."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()  # type: ignore[no-untyped-call]
        for task in list(self._tasks):
            task.cancel()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def declare_queryable(
    session: zenoh.Session, key_expr: str, handler: QueryHandler, *, complete: bool = False
) -> AsyncQueryable:
    """Serve `key_expr` with an async `handler` (see `AsyncQueryable`); call inside the loop."""
    return AsyncQueryable(session, key_expr, handler, complete=complete)


# --------------------------------------------------------------------------------------------
# Liveliness and discovery


def declare_alive(session: zenoh.Session, gantry_id: str, service: str) -> zenoh.LivelinessToken:
    """Announce `service` of `gantry_id` as alive until the token is undeclared or the session ends.

    Keep the returned token referenced: Zenoh undeclares a token whose Python object is dropped.
    """
    return session.liveliness().declare_token(alive_key(gantry_id, service))


async def alive_keys(
    session: zenoh.Session, pattern: str | None = None, *, timeout_s: float = 1.0
) -> list[str]:
    """The liveliness keys alive now under `pattern` (default: every gantry's services), sorted.

    Zenoh 1.10 quirk (measured here): a session that itself has a liveliness subscriber on
    these keys can get an empty answer for a moment after declaring it (~1 in 6 tries), even
    once the subscriber has seen the tokens. Use `Discovery` there, or ask from another session.
    """
    key = pattern if pattern is not None else alive_pattern()

    def run() -> list[str]:
        replies = session.liveliness().get(key, timeout=timeout_s)
        return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})

    return await asyncio.to_thread(run)


class Discovery:
    """The set of liveliness keys alive under a pattern, kept current by a background task."""

    def __init__(self, session: zenoh.Session, pattern: str | None = None, *, maxsize: int = 1024) -> None:
        self.pattern = pattern if pattern is not None else alive_pattern()
        self._alive: set[str] = set()
        self._changed = asyncio.Condition()
        self._sub = AsyncSubscriber(session, self.pattern, maxsize=maxsize, liveliness=True, history=True)
        self._task = asyncio.create_task(self._follow(), name=f"discovery {self.pattern}")

    @property
    def alive(self) -> frozenset[str]:
        return frozenset(self._alive)

    async def _follow(self) -> None:
        async for sample in self._sub:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            if self._sub.dropped:
                log.warning(
                    "discovery on %s dropped %d events; its view may be stale",
                    self.pattern,
                    self._sub.dropped,
                )
            async with self._changed:
                self._changed.notify_all()

    async def wait_for(self, key: str, *, present: bool = True, timeout_s: float = 5.0) -> None:
        """Return once `key` is alive (or gone, with ``present=False``); TimeoutError otherwise."""
        async with asyncio.timeout(timeout_s), self._changed:
            await self._changed.wait_for(lambda: (key in self._alive) == present)

    async def close(self) -> None:
        self._sub.close()
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()
