"""Zenoh queries on asyncio: `get`/`get_one` from a worker thread, and queryables whose async
handlers reply from the loop.

Error replies carry ``{"code", "message"}`` JSON, so a `LeafGraspError` raised by a queryable's
handler is raised again, same class, by `QueryReply.raise_for_error` / `get_one` on the caller.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import zenoh

from shared.errors import DependencyUnavailable, LeafGraspError
from shared.zenoh_io.keys import has_wildcard

__all__ = [
    "AsyncQueryable",
    "QueryAnswer",
    "QueryHandler",
    "QueryReply",
    "QueryRequest",
    "declare_queryable",
    "error_from_payload",
    "get",
    "get_one",
]

log = logging.getLogger(__name__)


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
        if not has_wildcard(self.key_expr):
            return self.key_expr
        asked = str(query.key_expr)
        if has_wildcard(asked):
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
