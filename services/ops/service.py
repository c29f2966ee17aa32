"""The ops service: its Zenoh node, the site view, and the operations that reach the gantries
(jobs, e-stops, pictures, the trainer's registry) over their HTTP APIs and Zenoh."""

from __future__ import annotations

import asyncio
import base64
import binascii
import logging
import time
from datetime import UTC, datetime
from typing import Any

import httpx
import zenoh
from pydantic import ValidationError

from services.ops.config import OpsSettings
from services.ops.schemas import (
    BedView,
    EstopOutcome,
    EstopReply,
    GantryList,
    JobPage,
    JobView,
    PlantView,
    TrainerView,
)
from services.ops.site_view import GantryEntry, SiteView
from shared.errors import BadInput, DependencyUnavailable, LeafGraspError, NotFound
from shared.messages import EstopRequest
from shared.wire import encode
from shared.zenoh_io.keys import Topic, key_for
from shared.zenoh_io.node import ZenohNode

__all__ = ["OpsService", "UpstreamError"]

log = logging.getLogger(__name__)

# An e-stop sent on Zenoh is confirmed by motion's own estop event; past this, ops also asks
# motion's HTTP API (a router away, a stream not yet followed).
_ZENOH_CONFIRM_S = 0.3


class UpstreamError(LeafGraspError):
    """A gantry's service refused the request: its status and error body are passed on."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message, code=code)
        self.http_status = status


class OpsService:
    def __init__(self, settings: OpsSettings) -> None:
        self.settings = settings
        self.client: httpx.AsyncClient | None = None
        self.site: SiteView | None = None
        self.node: ZenohNode | None = None
        self._beds: dict[str, list[dict[str, Any]]] = {}

    # ---- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        # Many gantries, one client: pooled connections to every service (a new client per call
        # costs ~18 ms here, PLATFORM.md).
        self.client = httpx.AsyncClient(timeout=self.settings.upstream_timeout_s,
                                        limits=httpx.Limits(max_connections=200, max_keepalive_connections=50))
        self.site = SiteView(self.settings, self.client)
        self.node = ZenohNode(service="ops", gantry_id=None, endpoint=self.settings.zenoh_connect,
                              declare=self.site.declare, log=log, http_url=self.settings.advertised_http_url(),
                              credentials=self.settings.zenoh_auth())
        self.node.start()

    async def stop(self) -> None:
        if self.node is not None:
            await self.node.stop()
        if self.site is not None:
            await self.site.close()
        if self.client is not None:
            await self.client.aclose()

    def readiness(self) -> dict[str, bool]:
        return {"zenoh": self.node is not None and self.node.ready}

    # ---- helpers -----------------------------------------------------------------------------

    @property
    def view(self) -> SiteView:
        if self.site is None:
            raise DependencyUnavailable("the ops service is not started")
        return self.site

    def _http(self) -> httpx.AsyncClient:
        if self.client is None:
            raise DependencyUnavailable("the ops service is not started")
        return self.client

    def _auth(self) -> dict[str, str]:
        token = self.settings.api_token
        return {"Authorization": f"Bearer {token.get_secret_value()}"} if token is not None else {}

    def entry(self, gantry_id: str) -> GantryEntry:
        entry = self.view.gantries.get(gantry_id)
        if entry is None or not entry.services:
            known = ", ".join(e.gantry_id for e in self.view.alive()) or "none"
            raise NotFound(f"no gantry {gantry_id!r} is alive (alive: {known})", code="unknown_gantry")
        return entry

    def url(self, entry: GantryEntry, service: str) -> str:
        base = entry.urls.get(service)
        if base is None:
            raise DependencyUnavailable(f"{entry.gantry_id}'s {service} service has not said where its HTTP API is"
                                        f" (alive: {', '.join(sorted(entry.services)) or 'nothing'})")
        return base

    async def _call(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        try:
            reply = await self._http().request(method, url, **kwargs)
        except httpx.HTTPError as exc:
            raise DependencyUnavailable(f"{url} did not answer: {type(exc).__name__}: {exc}") from exc
        if reply.status_code >= 400:
            raise _upstream_error(url, reply)
        return reply

    # ---- gantries ----------------------------------------------------------------------------

    def gantries(self) -> GantryList:
        return GantryList(gantries=[self.view.view(e) for e in self.view.alive()], at=datetime.now(UTC))

    async def bed(self, gantry_id: str) -> BedView:
        entry = self.entry(gantry_id)
        plants = self._beds.get(gantry_id)
        if plants is None:
            reply = await self._call("GET", f"{self.url(entry, 'motion')}/v1/bed")
            plants = self._beds[gantry_id] = list(reply.json().get("plants", []))
        last = self.view.last_by_plant(gantry_id)
        return BedView(gantry_id=gantry_id, plants=[
            PlantView(plant_id=p["plant_id"], x_m=p["x_m"], y_m=p["y_m"],
                      last_outcome=last[p["plant_id"]].outcome if p["plant_id"] in last else None,
                      last_reason=last[p["plant_id"]].reason if p["plant_id"] in last else None,
                      last_at=last[p["plant_id"]].started_at if p["plant_id"] in last else None)
            for p in plants])

    async def picture(self, gantry_id: str) -> bytes:
        entry = self.entry(gantry_id)
        reply = await self._call("GET", f"{self.url(entry, 'perception')}/v1/scenes/latest/image")
        return reply.content

    # ---- jobs --------------------------------------------------------------------------------

    async def jobs(self, *, gantry: str | None, status: str | None, limit: int, cursor: str | None) -> JobPage:
        after = _decode_cursor(cursor) if cursor else None
        entries = [self.entry(gantry)] if gantry else self.view.alive()
        targets = [e for e in entries if "motion" in e.urls]
        unreachable = [e.gantry_id for e in entries if "motion" not in e.urls]

        async def fetch(entry: GantryEntry) -> list[JobView]:
            reply = await self._call("GET", f"{entry.urls['motion']}/v1/jobs",
                                     params={"limit": self.settings.jobs_per_gantry})
            out = []
            for raw in reply.json().get("jobs", []):
                try:
                    out.append(JobView.model_validate({**raw, "gantry_id": entry.gantry_id}))
                except ValidationError as exc:
                    log.warning("%s: a job record did not parse: %s", entry.gantry_id, exc)
            return out

        results = await asyncio.gather(*(fetch(e) for e in targets), return_exceptions=True)
        jobs: list[JobView] = []
        for entry, result in zip(targets, results, strict=True):
            if isinstance(result, BaseException):
                if not isinstance(result, LeafGraspError):
                    raise result
                unreachable.append(entry.gantry_id)
                continue
            jobs.extend(j for j in result if status is None or j.status == status)
        jobs.sort(key=_job_order)
        if after is not None:
            jobs = [j for j in jobs if _job_order(j) > after]
        page, more = jobs[:limit], len(jobs) > limit
        return JobPage(jobs=page, next_cursor=_encode_cursor(page[-1]) if more and page else None,
                       unreachable=sorted(unreachable))

    async def submit_job(self, gantry_id: str, plants: list[str], idempotency_key: str | None) -> tuple[dict[str, Any], dict[str, str]]:
        entry = self.entry(gantry_id)
        headers = self._auth()
        if idempotency_key is not None:
            headers["Idempotency-Key"] = idempotency_key
        reply = await self._call("POST", f"{self.url(entry, 'motion')}/v1/jobs", json={"plants": plants},
                                 headers=headers)
        body = {"gantry_id": gantry_id, **reply.json()}
        out_headers = {"Location": f"/v1/jobs?gantry={gantry_id}"}
        if reply.headers.get("Idempotent-Replayed"):
            out_headers["Idempotent-Replayed"] = reply.headers["Idempotent-Replayed"]
        return body, out_headers

    async def job(self, gantry_id: str, job_id: str) -> JobView:
        entry = self.entry(gantry_id)
        reply = await self._call("GET", f"{self.url(entry, 'motion')}/v1/jobs/{job_id}")
        return JobView.model_validate({**reply.json(), "gantry_id": gantry_id})

    async def cancel_job(self, gantry_id: str, job_id: str) -> JobView:
        entry = self.entry(gantry_id)
        reply = await self._call("POST", f"{self.url(entry, 'motion')}/v1/jobs/{job_id}/cancel", headers=self._auth())
        return JobView.model_validate({**reply.json(), "gantry_id": gantry_id})

    async def reset(self, gantry_id: str) -> dict[str, Any]:
        entry = self.entry(gantry_id)
        reply = await self._call("POST", f"{self.url(entry, 'motion')}/v1/reset", headers=self._auth())
        body: dict[str, Any] = reply.json()
        if not body.get("estopped", True):
            entry.estopped, entry.estop_reason = False, None
        return body

    # ---- e-stop ------------------------------------------------------------------------------

    async def estop(self, gantry_ids: list[str] | None, reason: str) -> EstopReply:
        """Stop each gantry (every alive one when `gantry_ids` is None) at once, in parallel.

        The request goes on ``…/motion/estop`` first (no token: stopping is always allowed);
        motion's estop event confirms it. Without that confirmation within 0.3 s (a router away,
        a stream not followed yet), ops also calls motion's ``POST /v1/estop``."""
        entries = [self.entry(g) for g in gantry_ids] if gantry_ids is not None else self.view.alive()
        log.warning("e-stop of %s: %s", ", ".join(e.gantry_id for e in entries) or "no gantry", reason)
        results = await asyncio.gather(*(self._estop_one(e, reason) for e in entries))
        return EstopReply(results=list(results), all_confirmed=all(r.confirmed for r in results) and bool(results))

    async def _estop_one(self, entry: GantryEntry, reason: str) -> EstopOutcome:
        t0 = time.perf_counter()
        seen = self.view.estop_waiter(entry.gantry_id)
        sent = False
        node = self.node
        if node is not None:
            try:
                sent = node.put(key_for(entry.gantry_id, Topic.MOTION_ESTOP),
                                encode(EstopRequest(reason=reason, source="ops")),
                                priority=zenoh.Priority.REAL_TIME, express=True,
                                congestion_control=zenoh.CongestionControl.BLOCK)
            except zenoh.ZError as exc:
                log.error("%s: e-stop put failed: %s", entry.gantry_id, exc)
        error: str | None = None
        motion_ms: float | None = None
        confirmed = False
        if sent:
            try:
                event = await asyncio.wait_for(seen, _ZENOH_CONFIRM_S)
                confirmed, motion_ms = True, _float(event.get("total_ms"))
            except TimeoutError:
                pass
        if not confirmed:
            base = entry.urls.get("motion")
            if base is None:
                error = "motion's HTTP API is unknown and Zenoh did not confirm"
            else:
                try:
                    reply = await self._http().post(f"{base}/v1/estop", json={"reason": reason},
                                                    headers=self._auth(), timeout=self.settings.estop_timeout_s)
                    if reply.status_code == 200:
                        confirmed, motion_ms = True, _float(reply.json().get("total_ms"))
                    else:
                        error = f"motion answered {reply.status_code}: {reply.text[:200]}"
                except httpx.HTTPError as exc:
                    error = f"motion did not answer: {type(exc).__name__}"
        if not seen.done():
            seen.cancel()
        if confirmed:
            self.view.note_estop(entry.gantry_id, reason)
        else:
            log.error("%s: e-stop not confirmed: %s", entry.gantry_id, error)
        return EstopOutcome(gantry_id=entry.gantry_id, zenoh_sent=sent, confirmed=confirmed,
                            latency_ms=round((time.perf_counter() - t0) * 1000, 2), motion_total_ms=motion_ms,
                            error=error)

    # ---- trainer -----------------------------------------------------------------------------

    async def trainer(self) -> TrainerView:
        url = await self.view.resolve_trainer()
        if url is None:
            return TrainerView(reachable=False, error="the trainer has not said where its HTTP API is")
        try:
            models, jobs, decisions = await asyncio.gather(self._call("GET", f"{url}/v1/models"),
                                                           self._call("GET", f"{url}/v1/jobs"),
                                                           self._call("GET", f"{url}/v1/decisions"))
        except LeafGraspError as exc:
            self.view.trainer_url = None  # ask again next time: it may have moved
            return TrainerView(reachable=False, url=url, error=exc.message)
        body = models.json()
        return TrainerView(reachable=True, url=url, champion=body.get("champion"), challenger=body.get("challenger"),
                           champion_history=body.get("champion_history", []), models=body.get("models", []),
                           jobs=jobs.json().get("jobs", []), champion_changes=body.get("champion_changes", []),
                           decisions=decisions.json().get("decisions", []), store=body.get("store"))


def _float(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def _job_order(job: JobView) -> tuple[float, str, str]:
    """Newest first, then by gantry and id: a total order, so a cursor names one position."""
    return (-job.created_at.timestamp(), job.gantry_id, job.job_id)


def _encode_cursor(job: JobView) -> str:
    raw = f"{job.created_at.timestamp()!r}|{job.gantry_id}|{job.job_id}"
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def _decode_cursor(cursor: str) -> tuple[float, str, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        stamp, gantry, job_id = raw.split("|", 2)
        return (-float(stamp), gantry, job_id)
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raise BadInput("cursor is not one this service gave (pass next_cursor back as it came)",
                       code="bad_cursor") from None


def _upstream_error(url: str, reply: httpx.Response) -> LeafGraspError:
    """A gantry's 4xx passes through with its code and message; its 5xx is a 503 of ours."""
    code, message = f"upstream_{reply.status_code}", reply.text[:300]
    try:
        err = reply.json().get("error", {})
        code, message = str(err.get("code", code)), str(err.get("message", message))
    except (ValueError, AttributeError):
        pass
    if reply.status_code >= 500:
        return DependencyUnavailable(f"{url} failed ({reply.status_code} {code}): {message}")
    return UpstreamError(reply.status_code, code, message)

