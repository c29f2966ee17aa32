"""`leafgrasp replay FILE.mcap`: feed the scenes of a recording back to a grasp planner and compare
each new plan with the one recorded live.

A recording (`leafgrasp record`) keeps every scene and plan byte for byte
(``/<g>/leafgrasp/{scene,plan}``, ``leafgrasp_msgs/msg/WireMessage``). By default each scene is planned
in this process by the library the grasp service runs (`GraspPlanner`, the shipped model or
``--model``, the recorded plan's mode); with ``--connect`` it is published to a running grasp
service of gantry ``--gantry`` (give it a gantry id of its own: a grasp service plans a scene id
once and would answer with the plan it already made) and that service's plan is compared.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.errors import BadInput

if TYPE_CHECKING:  # light at import: `leafgrasp --help` must not load OpenCV or rosbags
    from shared.plan import GraspPlan
    from shared.scene import LeafScene

__all__ = ["ReplayResult", "compare_plans", "read_recording", "register_replay", "replay_offline"]

EXIT_DIFFERENT = 3  # a replayed plan differs from the recorded one (CONTRACTS.md reserves 1 and 2)
_TOLERANCE = 1e-6  # metres, pixels and scores: float noise, not a different decision


@dataclass
class Recorded:
    scene: LeafScene
    scene_payload: bytes
    plan: GraspPlan | None = None


@dataclass
class ReplayResult:
    scene_id: str
    plant_id: str | None
    recorded: GraspPlan
    replayed: GraspPlan
    differences: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return not self.differences

    def line(self) -> str:
        p = self.recorded
        what = (f"{p.status}, leaf {p.leaf_id}, pixel {tuple(round(v, 1) for v in p.grasp.pixel)}"
                if p.grasp is not None else f"{p.status} ({p.reason or p.error or ''})")
        verdict = "same plan" if self.identical else "DIFFERENT: " + "; ".join(self.differences)
        return f"{self.scene_id} (plant {self.plant_id}): {what}: {verdict}"


def _wire_topics(path: Path) -> Iterator[tuple[str, bytes]]:
    from mcap.reader import make_reader

    from services.ros2_bridge.ros_types import Types, deserialize

    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if schema is None or schema.name != Types.WIRE_MESSAGE:
                continue
            wire = deserialize(message.data, Types.WIRE_MESSAGE)
            yield channel.topic, bytes(wire.data)


def read_recording(path: Path) -> list[Recorded]:
    """The recorded scenes that have a recorded plan, in recording order."""
    from shared.plan import GraspPlan
    from shared.scene_wire import decode_scene
    from shared.wire import decode

    if not path.is_file():
        raise BadInput(f"recording {path} does not exist")
    scenes: dict[str, Recorded] = {}
    plans: list[GraspPlan] = []
    for topic, payload in _wire_topics(path):
        if topic.endswith("/leafgrasp/scene"):
            scene = decode_scene(payload)
            scenes[scene.info.scene_id] = Recorded(scene, payload)
        elif topic.endswith("/leafgrasp/plan"):
            plan, _ = decode(payload, GraspPlan)
            plans.append(plan)
    found = []
    for plan in plans:
        rec = scenes.get(plan.scene)
        if rec is not None and rec.plan is None:
            rec.plan = plan
            found.append(rec)
    return found


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, float | int) and isinstance(b, float | int):
        return (math.isnan(a) and math.isnan(b)) or abs(float(a) - float(b)) <= _TOLERANCE
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    return bool(a == b)


# What a plan decides; ids, cycle bookkeeping and timings are not decisions.
_COMPARED = ("status", "reason", "error", "leaf_id", "grasp", "leaves", "pareto_front", "candidates", "mode",
             "decided_by", "model_version", "vertical")


def compare_plans(recorded: GraspPlan, replayed: GraspPlan) -> list[str]:
    """The decision fields in which two plans differ (empty: the same plan)."""
    a, b = recorded.model_dump(mode="json"), replayed.model_dump(mode="json")
    return [f"{name}: {a[name]!r} → {b[name]!r}" if name not in ("candidates", "leaves")
            else f"{name} differ" for name in _COMPARED if not _close(a[name], b[name])]


def replay_offline(recordings: list[Recorded], *, model_dir: Path | None = None) -> list[ReplayResult]:
    """Plan every recorded scene again in this process, with the recorded plan's mode."""
    from services.grasp.commands import load_planner

    planners: dict[str, Any] = {}
    results = []
    for rec in recordings:
        assert rec.plan is not None
        planner = planners.get(rec.plan.mode)
        if planner is None:
            planner = planners[rec.plan.mode] = load_planner(rec.plan.mode, [], model_dir)
        replayed = planner.plan(rec.scene).plan
        results.append(ReplayResult(rec.scene.info.scene_id, rec.scene.info.plant_id, rec.plan, replayed,
                                    compare_plans(rec.plan, replayed)))
    return results


async def replay_live(recordings: list[Recorded], endpoint: str, gantry: str, *, timeout_s: float = 60.0
                      ) -> list[ReplayResult]:
    """Publish every recorded scene to gantry `gantry`'s grasp service and ask it for the plan."""
    from shared.messages import PlanRequest
    from shared.plan import GraspPlan
    from shared.scene_wire import encode_scene
    from shared.wire import decode, encode
    from shared.zenoh_io.keys import Topic, key_for
    from shared.zenoh_io.query import get_one
    from shared.zenoh_io.session import client_config, close_session, open_session_async

    session = await open_session_async(client_config(endpoint, connect_timeout_ms=5000), attempts=2)
    results = []
    try:
        for rec in recordings:
            assert rec.plan is not None
            cycle = rec.scene.info.cycle_id or f"replay-{uuid.uuid4().hex[:8]}"
            session.put(key_for(gantry, Topic.PERCEPTION_SCENE), encode_scene(rec.scene))
            request = PlanRequest(scene_id=rec.scene.info.scene_id, cycle_id=cycle, plant_id=rec.scene.info.plant_id)
            reply = await get_one(session, key_for(gantry, Topic.GRASP_PLAN_REQUEST), encode(request),
                                  timeout_s=timeout_s)
            replayed, _ = decode(reply.payload, GraspPlan)
            results.append(ReplayResult(rec.scene.info.scene_id, rec.scene.info.plant_id, rec.plan, replayed,
                                        compare_plans(rec.plan, replayed)))
    finally:
        await close_session(session)
    return results


def cmd_replay(args: argparse.Namespace) -> int:
    recordings = read_recording(args.recording)
    if not recordings:
        raise BadInput(f"{args.recording} holds no scene with its plan (recorded with `leafgrasp record`?)")
    if args.connect:
        results = asyncio.run(replay_live(recordings, args.connect, args.gantry))
    else:
        results = replay_offline(recordings, model_dir=args.model)
    for result in results:
        print(result.line(), flush=True)
    same = sum(r.identical for r in results)
    print(f"replayed {len(results)} scenes: {same} identical, {len(results) - same} different")
    if args.json is not None:
        args.json.write_text(json.dumps([{"scene": r.scene_id, "plant_id": r.plant_id, "identical": r.identical,
                                          "differences": r.differences,
                                          "recorded": r.recorded.model_dump(mode="json"),
                                          "replayed": r.replayed.model_dump(mode="json")} for r in results],
                                        indent=1))
    return 0 if same == len(results) else EXIT_DIFFERENT


def register_replay(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `replay` (recorded scenes back to a grasp planner, plans compared)."""
    p = sub.add_parser("replay", help="plan a recording's scenes again and compare with the recorded plans "
                                      f"(exit {EXIT_DIFFERENT} when one differs)")
    p.add_argument("recording", type=Path, help="an MCAP file written by `leafgrasp record`")
    p.add_argument("--model", type=Path, default=None, help="model directory (default: the shipped model)")
    p.add_argument("--connect", default=None, help="a router: replay to a running grasp service instead")
    p.add_argument("--gantry", default="replay", help="with --connect: the grasp service's gantry id")
    p.add_argument("--json", type=Path, default=None, help="write both plans of every scene here")
    p.set_defaults(func=cmd_replay)
