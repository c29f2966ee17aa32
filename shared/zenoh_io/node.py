"""One service's presence on Zenoh: the connect loop, its declarations, liveliness, the tasks that
follow its subscriptions, and the order in which all of that stops.

Every service owns one `ZenohNode`. The node connects in the background until the router
answers (a service starts before its router and reports not-ready meanwhile), then calls the
service's `declare(node)` to subscribe and serve, and only then declares the liveliness token:
a peer that sees the service alive finds its queryables there. `stop` undoes it in reverse:
queryables refuse new queries first, subscribers close, the node's tasks are cancelled, the
token is withdrawn and the session closes off the event loop.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

import zenoh

from shared.errors import DependencyUnavailable, LeafGraspError
from shared.messages import ServiceEndpoint
from shared.tasks import BackgroundTasks
from shared.wire import encode
from shared.zenoh_io.access import Role, ZenohCredentials, permits
from shared.zenoh_io.keys import http_key, key_for
from shared.zenoh_io.liveliness import declare_alive
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import AsyncQueryable, QueryHandler, QueryRequest, declare_queryable
from shared.zenoh_io.session import close_session, connect_until_available

__all__ = ["ZenohNode", "PayloadHandler", "SampleHandler"]

PayloadHandler = Callable[[bytes], Awaitable[None]]
SampleHandler = Callable[[zenoh.Sample], Awaitable[None]]


class ZenohNode:
    """`service` of `gantry_id` (None for site-wide services, which declare no token); with
    `credentials` its session authenticates (a locked-down router refuses it otherwise)."""

    def __init__(
        self,
        *,
        service: str,
        gantry_id: str | None,
        endpoint: str | list[str],
        declare: Callable[[ZenohNode], Awaitable[None]] | None = None,
        log: logging.Logger | None = None,
        http_url: str | None = None,
        credentials: ZenohCredentials | None = None,
    ) -> None:
        self.service = service
        self.http_url = http_url
        self.gantry_id = gantry_id
        self.endpoint = endpoint
        self._credentials = credentials
        self._log = log or logging.getLogger(f"{__name__}.{service}")
        self.tasks = BackgroundTasks(self._log)
        self._declare = declare
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._subscribers: list[AsyncSubscriber] = []
        self._queryables: list[AsyncQueryable] = []
        self._connected = asyncio.Event()
        self._stopping = False

    # ---- state -------------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session | None:
        """The open session once connected and declared; None before and after."""
        return self._session

    @property
    def ready(self) -> bool:
        return self._session is not None and not self._stopping

    def key(self, topic: str) -> str:
        """``leafgrasp/<gantry_id>/<topic>`` for this node's gantry."""
        if self.gantry_id is None:
            raise ValueError(f"the {self.service} node serves the site, not a gantry: it has no per-gantry keys")
        return key_for(self.gantry_id, topic)

    async def connected(self, timeout_s: float | None = None) -> zenoh.Session:
        """The session, waiting for the connection if need be (TimeoutError after `timeout_s`);
        DependencyUnavailable once the node is stopping."""
        if self._stopping:
            raise DependencyUnavailable(f"the {self.service} node is stopping")
        async with asyncio.timeout(timeout_s):
            await self._connected.wait()
        if self._session is None:
            raise DependencyUnavailable(f"the {self.service} node is stopping")
        return self._session

    # ---- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start connecting in the background (call inside the loop that will serve the node)."""
        self.tasks.spawn(self._connect(), f"{self.service} zenoh connect")

    async def _connect(self) -> None:
        session = await connect_until_available(self.endpoint, credentials=self._credentials)
        if self._stopping:
            await close_session(session)
            return
        self._session = session
        if self._declare is not None:
            await self._declare(self)
        if self.http_url is not None:
            # Before the token: whoever sees the service alive can ask where its HTTP API is.
            endpoint = encode(ServiceEndpoint(service=self.service, gantry_id=self.gantry_id, http_url=self.http_url))

            async def where(_request: QueryRequest) -> bytes:
                return endpoint

            self.serve(http_key(self.gantry_id, self.service), where)
        if self.gantry_id is not None:
            self._token = declare_alive(session, self.gantry_id, self.service)
        self._connected.set()
        self._log.info("%s on zenoh%s", self.service, "" if self.gantry_id is None else f": gantry {self.gantry_id}")

    async def stop(self) -> None:
        self._stopping = True
        for queryable in self._queryables:
            queryable.close()
        for sub in self._subscribers:
            sub.close()
        await self.tasks.cancel_all()
        session, self._session = self._session, None
        self._connected.set()  # wake waiters: they see the node stopping
        token, self._token = self._token, None
        await close_session(session, token)

    # ---- declarations (from `declare`, or later while connected) ------------------------------

    def _check_grant(self, role: Role, key_expr: str) -> None:
        # The router's ACL is built from the same table: a declaration outside it would be dropped
        # silently there, so it is refused here, loudly, even against an open router.
        if self._credentials is not None and not permits(self.service, self.gantry_id, role, key_expr):
            raise ValueError(
                f"{self.service} has no Zenoh grant to {role} {key_expr}: add it to shared/zenoh_io/access.py"
            )

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise DependencyUnavailable(f"the {self.service} node is not connected to zenoh")
        return self._session

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        """A task the node owns: cancelled by `stop`, its failure logged."""
        return self.tasks.spawn(coro, name)

    def subscribe(self, key_expr: str, handler: PayloadHandler, *, maxsize: int, name: str) -> AsyncSubscriber:
        """Follow `key_expr`, calling `handler(payload)` for each sample, one at a time. A handler's
        LeafGraspError is logged as a refused message, anything else with its traceback: one bad
        message never stops the stream."""
        self._check_grant(Role.SUBSCRIBE, key_expr)
        sub = AsyncSubscriber(self._require_session(), key_expr, maxsize=maxsize)
        self._subscribers.append(sub)
        self.spawn(self._follow_payloads(sub, handler), name)
        return sub

    def subscribe_samples(
        self,
        key_expr: str,
        handler: SampleHandler,
        *,
        maxsize: int,
        name: str,
        liveliness: bool = False,
        history: bool = False,
    ) -> AsyncSubscriber:
        """Like `subscribe`, but `handler` gets the whole sample (kind, key): liveliness, wildcards."""
        self._check_grant(Role.WATCH if liveliness else Role.SUBSCRIBE, key_expr)
        sub = AsyncSubscriber(
            self._require_session(), key_expr, maxsize=maxsize, liveliness=liveliness, history=history
        )
        self._subscribers.append(sub)
        self.spawn(self._follow_samples(sub, handler), name)
        return sub

    def serve(self, key_expr: str, handler: QueryHandler, *, complete: bool = False) -> AsyncQueryable:
        """Answer queries on `key_expr` with an async `handler` (see `AsyncQueryable`)."""
        self._check_grant(Role.SERVE, key_expr)
        queryable = declare_queryable(self._require_session(), key_expr, handler, complete=complete)
        self._queryables.append(queryable)
        return queryable

    def put(self, key_expr: str, payload: bytes, **kwargs: Any) -> bool:
        """Put when connected; False (nothing sent) otherwise. Zenoh loses puts while the router is
        away anyway: what must not be lost goes through a queryable with a confirmed reply."""
        session = self._session
        if session is None:
            return False
        self._check_grant(Role.PUBLISH, key_expr)
        session.put(key_expr, payload, **kwargs)
        return True

    async def _follow_payloads(self, sub: AsyncSubscriber, handle: PayloadHandler) -> None:
        async for sample in sub:
            payload = sample.payload.to_bytes()
            # A received sample may pin the sender's shared-memory buffer: held here until the next
            # one arrives, the sender's next large put finds its pool full and falls back to
            # copying over the socket (a 10.9 MB scene: 3 → 17 ms).
            del sample
            await self._guarded(sub, handle(payload))

    async def _follow_samples(self, sub: AsyncSubscriber, handle: SampleHandler) -> None:
        async for sample in sub:
            await self._guarded(sub, handle(sample))

    async def _guarded(self, sub: AsyncSubscriber, handling: Awaitable[None]) -> None:
        try:
            await handling
        except LeafGraspError as exc:
            self._log.warning("message on %s refused: %s", sub.key_expr, exc.message)
        except Exception:
            self._log.exception("message on %s could not be handled", sub.key_expr)
