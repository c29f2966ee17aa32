"""What the ops service knows of the site: the gantries alive, where their HTTP APIs are, their
latest state, plans, models and cycles, and one merged event stream of all of them.

Fed by the ops Zenoh node (liveliness, ``…/motion/state``, ``…/grasp/plan``, ``…/grasp/model``)
and by each motion's event stream (jobs, cycles, e-stops), which `relay.follow_events` follows
over HTTP. Every change is also an event of `events` (ids numbered by this process).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import httpx
import zenoh
from pydantic import ValidationError

from services.ops.config import OpsSettings
from services.ops.relay import UpstreamEvent, follow_events
from services.ops.schemas import CycleView, GantryView, JobView, PlanView
from shared.errors import LeafGraspError
from shared.messages import ModelStatus, MotionState, ServiceEndpoint
from shared.plan import GraspPlan
from shared.sse import EventHub
from shared.wire import decode
from shared.zenoh_io.keys import http_key, parse_alive_key
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import get, get_one

__all__ = ["GantryEntry", "SiteView"]

log = logging.getLogger(__name__)

_ENDPOINT_TIMEOUT_S = 2.0
_JOBS_KEPT = 200


@dataclass
class _Job:
    job_id: str
    status: str
    plants: list[str]
    cycles_done: int = 0


@dataclass
class GantryEntry:
    gantry_id: str
    discovered_at: datetime
    services: set[str] = field(default_factory=set)
    urls: dict[str, str] = field(default_factory=dict)
    state: MotionState | None = None
    state_monotonic: float | None = None
    estopped: bool = False
    estop_reason: str | None = None
    model: ModelStatus | None = None
    last_plan: PlanView | None = None
    cycles: deque[CycleView] = field(default_factory=deque)
    cycle_ids: set[str] = field(default_factory=set)
    jobs: dict[str, _Job] = field(default_factory=dict)
    relay: asyncio.Task[None] | None = None


class SiteView:
    """Built in the ops service's lifespan; `declare` is the ops node's declaration callback."""

    def __init__(self, settings: OpsSettings, client: httpx.AsyncClient) -> None:
        self.settings = settings
        self.client = client
        self.events = EventHub(ring_size=settings.event_ring)
        self.gantries: dict[str, GantryEntry] = {}
        self.trainer_url: str | None = None
        self.node: ZenohNode | None = None
        self._changed = asyncio.Event()
        self._estop_waiters: dict[str, list[asyncio.Future[dict[str, Any]]]] = {}

    # ---- Zenoh ----------------------------------------------------------------------------

    async def declare(self, node: ZenohNode) -> None:
        from shared.zenoh_io.keys import Topic, alive_pattern, every_gantry

        self.node = node
        self.events.bind_loop(asyncio.get_running_loop())
        node.subscribe_samples(alive_pattern(), self._on_alive, maxsize=1024, name="ops discovery",
                               liveliness=True, history=True)
        node.subscribe(every_gantry(Topic.MOTION_STATE), self._on_state, maxsize=256, name="ops motion state")
        node.subscribe(every_gantry(Topic.GRASP_MODEL), self._on_model, maxsize=64, name="ops grasp model")
        node.subscribe_samples(every_gantry(Topic.GRASP_PLAN), self._on_plan, maxsize=64, name="ops grasp plans")

    def _entry(self, gantry_id: str) -> GantryEntry:
        entry = self.gantries.get(gantry_id)
        if entry is None:
            entry = GantryEntry(gantry_id, datetime.now(UTC), cycles=deque(maxlen=self.settings.history_cycles))
            self.gantries[gantry_id] = entry
        return entry

    async def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            gantry_id, service = parse_alive_key(str(sample.key_expr))
        except ValueError:
            return
        entry = self._entry(gantry_id)
        if sample.kind == zenoh.SampleKind.PUT:
            entry.services.add(service)
            self.events.publish("gantry", {"gantry_id": gantry_id, "service": service, "alive": True})
            assert self.node is not None
            self.node.spawn(self._resolve(entry, service), f"ops resolve {gantry_id}/{service}")
        else:
            entry.services.discard(service)
            entry.urls.pop(service, None)
            self.events.publish("gantry", {"gantry_id": gantry_id, "service": service, "alive": False})
            if service == "motion" and entry.relay is not None:
                entry.relay.cancel()
                entry.relay = None
        self._changed.set()

    async def _resolve(self, entry: GantryEntry, service: str) -> None:
        """Ask the service where its HTTP API is (the answer is there before its token)."""
        assert self.node is not None
        session = await self.node.connected()
        try:
            reply = await get_one(session, http_key(entry.gantry_id, service), timeout_s=_ENDPOINT_TIMEOUT_S)
            info, _ = decode(reply.payload, ServiceEndpoint)
        except LeafGraspError as exc:
            log.warning("%s/%s is alive but did not say where its HTTP API is: %s", entry.gantry_id, service,
                        exc.message)
            return
        if service not in entry.services:
            return  # gone meanwhile
        entry.urls[service] = info.http_url
        log.info("%s/%s at %s", entry.gantry_id, service, info.http_url)
        if service == "motion" and entry.relay is None:
            entry.relay = self.node.spawn(self._follow_motion(entry), f"ops events {entry.gantry_id}")
        if service == "grasp" and entry.model is None:
            await self._read_model(entry, info.http_url)
        self._changed.set()

    async def _read_model(self, entry: GantryEntry, base: str) -> None:
        """What grasp serves now: ``…/grasp/model`` is put only when it changes, so a late joiner asks."""
        try:
            reply = await self.client.get(f"{base}/v1/model", timeout=self.settings.upstream_timeout_s)
            reply.raise_for_status()
            body = reply.json()
            if entry.model is None:
                entry.model = ModelStatus(gantry_id=entry.gantry_id, version=body.get("version"),
                                          since=body.get("since") or datetime.now(UTC))
        except (httpx.HTTPError, ValueError, ValidationError) as exc:
            log.info("%s: grasp's model could not be read (%s); waiting for its next status", entry.gantry_id, exc)

    async def resolve_trainer(self) -> str | None:
        """The site trainer's HTTP address (asked once, and again after a failure)."""
        if self.trainer_url is not None:
            return self.trainer_url
        if self.node is None or self.node.session is None:
            return None
        try:
            replies = await get(self.node.session, http_key(None, "trainer"), timeout_s=_ENDPOINT_TIMEOUT_S)
            urls = [decode(r.payload, ServiceEndpoint)[0].http_url for r in replies if r.ok]
        except LeafGraspError as exc:
            log.info("the trainer did not say where its HTTP API is: %s", exc.message)
            return None
        # Several trainers may share the site's database: the leader's registry is the current one.
        for url in urls:
            try:
                role = (await self.client.get(f"{url}/v1/leadership", timeout=self.settings.upstream_timeout_s)).json()
            except (httpx.HTTPError, ValueError):
                continue
            if isinstance(role, dict) and role.get("role") == "leader":
                self.trainer_url = url
                return url
        self.trainer_url = urls[0] if urls else None
        return self.trainer_url

    async def _on_state(self, payload: bytes) -> None:
        state, _ = decode(payload, MotionState)
        entry = self.gantries.get(state.gantry_id)
        if entry is None:
            return  # not (yet) alive: discovery decides what a gantry is
        entry.state, entry.state_monotonic = state, time.monotonic()
        if state.estopped != entry.estopped:
            # Motion's events and its Zenoh state travel apart: a state put just before the latch
            # can land after the estop event. The latest word wins, and a change is an event, so
            # the page never keeps the older one.
            entry.estopped = state.estopped
            if not state.estopped:
                entry.estop_reason = None
            self.events.publish("state", {"gantry_id": state.gantry_id, "kind": "estop_latch",
                                          "estopped": state.estopped})
            self._changed.set()

    async def _on_model(self, payload: bytes) -> None:
        status, _ = decode(payload, ModelStatus)
        entry = self.gantries.get(status.gantry_id)
        if entry is None:
            return
        changed = entry.model is None or entry.model.version != status.version
        entry.model = status
        if changed:
            self.events.publish("model", {"gantry_id": status.gantry_id, "version": status.version})

    async def _on_plan(self, sample: zenoh.Sample) -> None:
        gantry_id = str(sample.key_expr).split("/")[1]  # leafgrasp/<g>/grasp/plan
        if gantry_id not in self.gantries:
            return
        plan, _ = decode(sample.payload.to_bytes(), GraspPlan)
        entry = self.gantries[gantry_id]
        entry.last_plan = PlanView(
            plan_id=plan.plan_id, scene=plan.scene, plant_id=plan.plant_id, cycle_id=plan.cycle_id,
            status=plan.status, reason=plan.reason, leaf_id=plan.leaf_id,
            grasp_pixel=plan.grasp.pixel if plan.grasp else None, score=plan.grasp.score if plan.grasp else None,
            decided_by=plan.decided_by, model_version=plan.model_version, received_at=datetime.now(UTC),
            picture_url=f"/v1/gantries/{gantry_id}/picture?plan={plan.plan_id}",
        )
        self.events.publish("plan", {"gantry_id": gantry_id, **entry.last_plan.model_dump(mode="json")})

    # ---- motion's event stream -------------------------------------------------------------

    async def _follow_motion(self, entry: GantryEntry) -> None:
        gid = entry.gantry_id

        def url() -> str | None:
            base = entry.urls.get("motion")
            return None if base is None else f"{base}/v1/events"

        async def handle(event: UpstreamEvent) -> None:
            self._apply(entry, event)

        # Follow first, then read what happened before: a cycle in between comes twice, and
        # cycles are kept by id, so it counts once.
        follower = asyncio.create_task(follow_events(self.client, url, handle, name=f"{gid}/motion"),
                                       name=f"ops follow {gid}")
        try:
            await self._backfill(entry)
            await follower
        finally:
            follower.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await follower

    async def _backfill(self, entry: GantryEntry) -> None:
        base = entry.urls.get("motion")
        if base is None:
            return
        try:
            reply = await self.client.get(f"{base}/v1/jobs", params={"limit": 50},
                                          timeout=self.settings.upstream_timeout_s)
            reply.raise_for_status()
            state = await self.client.get(f"{base}/v1/state", timeout=self.settings.upstream_timeout_s)
            state.raise_for_status()
        except httpx.HTTPError as exc:
            log.warning("%s: could not read motion's jobs (%s); history starts now", entry.gantry_id, exc)
            return
        body = state.json()
        entry.estopped = bool(body.get("estopped"))
        latch = body.get("latch") or {}
        entry.estop_reason = latch.get("reason") if entry.estopped else None
        for raw in reversed(reply.json().get("jobs", [])):  # oldest first, as they happened
            try:
                job = JobView.model_validate({"gantry_id": entry.gantry_id, **raw})
            except ValidationError:
                continue
            entry.jobs.setdefault(job.job_id, _Job(job.job_id, job.status, job.plants, len(job.cycles)))
            for cycle in job.cycles:
                self._add_cycle(entry, cycle)
        self._changed.set()

    def _add_cycle(self, entry: GantryEntry, cycle: CycleView) -> bool:
        key = cycle.cycle_id or f"{cycle.plant_id}@{cycle.started_at}"
        if key in entry.cycle_ids:
            return False
        if entry.cycles.maxlen is not None and len(entry.cycles) == entry.cycles.maxlen:
            old = entry.cycles[0]
            entry.cycle_ids.discard(old.cycle_id or f"{old.plant_id}@{old.started_at}")
        entry.cycles.append(cycle)
        entry.cycle_ids.add(key)
        return True

    def _apply(self, entry: GantryEntry, event: UpstreamEvent) -> None:
        data = dict(event.data)
        gid = entry.gantry_id
        if event.type == "job":
            job_id = str(data.get("job_id", ""))
            job = entry.jobs.get(job_id)
            if job is None:
                job = entry.jobs[job_id] = _Job(job_id, str(data.get("status", "queued")), list(data.get("plants", [])))
                while len(entry.jobs) > _JOBS_KEPT:
                    entry.jobs.pop(next(iter(entry.jobs)))
            job.status = str(data.get("status", job.status))
            if data.get("plants"):
                job.plants = list(data["plants"])
        elif event.type == "cycle":
            try:
                cycle = CycleView.model_validate(data)
            except ValidationError:
                log.warning("%s: a cycle event did not parse: %s", gid, data)
                return
            if not self._add_cycle(entry, cycle):
                return
            job = entry.jobs.get(str(data.get("job_id", "")))
            if job is not None:
                job.cycles_done += 1
        elif event.type == "estop":
            for waiter in self._estop_waiters.pop(gid, []):
                if not waiter.done():
                    waiter.set_result(data)
            entry.estopped = True
            entry.estop_reason = str(data.get("reason") or data.get("kind") or "e-stop")
        elif event.type == "state":
            if data.get("kind") == "reset":
                entry.estopped, entry.estop_reason = False, None
            elif data.get("kind") == "tick" and "estopped" in data:
                entry.estopped = bool(data["estopped"])
                latch = data.get("latch") or {}
                entry.estop_reason = latch.get("reason") if entry.estopped else None
        elif event.type == "gap":
            pass  # relayed below: a client of ours learns that this gantry's stream skipped
        data.pop("gantry_id", None)
        self.events.publish(event.type, {"gantry_id": gid, "upstream_id": event.id, **data})
        self._changed.set()

    # ---- views ------------------------------------------------------------------------------

    def estop_waiter(self, gantry_id: str) -> asyncio.Future[dict[str, Any]]:
        """Resolved with the data of `gantry_id`'s next estop event (motion's confirmation)."""
        waiter: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        waiters = self._estop_waiters.setdefault(gantry_id, [])
        waiters[:] = [w for w in waiters if not w.done()]
        waiters.append(waiter)
        return waiter

    def note_estop(self, gantry_id: str, reason: str) -> None:
        """Motion confirmed an e-stop that ops sent: visible here at once, before its next event."""
        entry = self.gantries.get(gantry_id)
        if entry is not None:
            entry.estopped, entry.estop_reason = True, reason
            self._changed.set()

    def view(self, entry: GantryEntry) -> GantryView:
        state = entry.state
        window = self.settings.success_window_cycles
        recent = list(entry.cycles)[-window:]
        sampled = sum(1 for c in recent if c.outcome == "sampled")
        job_id = state.job_id if state is not None else None
        job = entry.jobs.get(job_id) if job_id else None
        if job is None:  # the job not finished yet, else the latest one (how it ended stays in view)
            job = next((j for j in reversed(entry.jobs.values()) if j.status in ("queued", "running")), None)
        if job is None and entry.jobs:
            job = next(reversed(entry.jobs.values()))
        current_plant = None
        if job is not None and job.status == "running" and job.cycles_done < len(job.plants):
            current_plant = job.plants[job.cycles_done]
        return GantryView(
            gantry_id=entry.gantry_id,
            services=sorted(entry.services),
            reachable="motion" in entry.urls,
            state=state.state if state else None,
            connected=state.connected if state else None,
            homed=state.homed if state else None,
            position_mm=state.position_mm if state else {},
            estopped=entry.estopped,
            estop_reason=entry.estop_reason,
            state_age_s=None if entry.state_monotonic is None else round(time.monotonic() - entry.state_monotonic, 3),
            job_id=job.job_id if job else None,
            job_status=job.status if job else None,  # type: ignore[arg-type]
            job_plants=len(job.plants) if job else None,
            job_cycles_done=job.cycles_done if job else None,
            current_plant=current_plant,
            model_version=entry.model.version if entry.model else None,
            model_since=entry.model.since if entry.model else None,
            last_plan=entry.last_plan,
            success_rate=(sampled / len(recent)) if recent else None,
            success_window=window,
            cycles_counted=len(recent),
            discovered_at=entry.discovered_at,
        )

    def alive(self) -> list[GantryEntry]:
        """Gantries with at least one service alive, by id."""
        return [self.gantries[g] for g in sorted(self.gantries) if self.gantries[g].services]

    def history(self, gantry_id: str) -> list[CycleView]:
        entry = self.gantries.get(gantry_id)
        return list(entry.cycles) if entry is not None else []

    def last_by_plant(self, gantry_id: str) -> dict[str, CycleView]:
        out: dict[str, CycleView] = {}
        for cycle in self.history(gantry_id):
            out[cycle.plant_id] = cycle
        return out

    async def close(self) -> None:
        for entry in self.gantries.values():
            if entry.relay is not None:
                entry.relay.cancel()
        self.events.close()

