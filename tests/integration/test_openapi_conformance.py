"""schemathesis against every service's own OpenAPI, over real HTTP: no 500, and every status code
a route answers is one its OpenAPI documents (`status_code_conformance`; a documented 503, a
dependency down, is an answer, not a failure).

Each service runs as it does in the stack (uvicorn, a real Zenoh router, the sim's firmware
emulators on ptys for motion). Every operation is called with generated data twice over: without
the token (the 401 path, answered before any body is read) and with it (validation and the
handlers), except the few whose success starts heavy work (training, a bed reset), which get
only the first.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase
from schemathesis import GenerationMode
from schemathesis.checks import status_code_conformance

from services.grasp.app import create_app as create_grasp_app
from services.grasp.settings import GraspSettings
from services.motion.app import create_app as create_motion_app
from services.motion.config import MotionSettings
from services.ops.app import create_app as create_ops_app
from services.ops.config import OpsSettings
from services.perception.app import create_app as create_perception_app
from services.perception.settings import PerceptionSettings
from services.sim.app import SimTwin
from services.sim.app import create_app as create_sim_app
from services.sim.scenes import write_scene_folder
from services.trainer.app import create_app as create_trainer_app
from shared.http import running_server
from tests.integration.test_trainer_service import trainer_settings
from tests.unit.test_motion_jobs import FAST, sim_settings

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

TOKEN = "conformance-token-0123456789"
EXAMPLES = 12  # per operation and per auth mode: ~60 operations, a minute or two in all here
# Operations whose success starts expensive work: called without the token only.
# A fault drill that pulls a serial cable under the motion service being checked is one of them too.
NO_TOKEN_ONLY = {("trainer", "POST", "/v1/train"), ("sim", "POST", "/v1/reset"),
                 ("sim", "POST", "/v1/devices/{device}/unplug")}
# An endless event stream has no response to validate (its 200 is covered by the motion tests).
SKIPPED = {("motion", "GET", "/v1/events"), ("ops", "GET", "/v1/events")}
# A full stereo render per call (~1 s): two examples are enough for a route without parameters.
FEW_EXAMPLES = {("sim", "GET", "/v1/camera/stereo"): 2}


@contextlib.asynccontextmanager
async def _services(tmp: Path, router: str, small_scene: Any) -> AsyncIterator[dict[str, str]]:
    twin = SimTwin(sim_settings(tmp / "sim"))
    common: dict[str, Any] = {"gantry_id": "g1", "zenoh_connect": router, "api_token": TOKEN}
    scenes = tmp / "scenes"
    write_scene_folder(small_scene, scenes)  # the files camera has a pair to serve
    async with contextlib.AsyncExitStack() as stack:
        urls = {"sim": await stack.enter_async_context(
            running_server(create_sim_app(twin.settings.model_copy(update={"api_token": TOKEN}), twin=twin)))}
        twin.world.warm()
        motion = MotionSettings(data_dir=tmp / "sim", api_token=TOKEN, **{**FAST, "plan_source": "none"})
        urls["motion"] = await stack.enter_async_context(
            running_server(create_motion_app(motion, wait_connected_s=10.0), timeout_s=30))
        urls["grasp"] = await stack.enter_async_context(running_server(create_grasp_app(
            GraspSettings(**common, data_dir=tmp / "grasp", fetch_latest_release=False)), timeout_s=30))
        urls["perception"] = await stack.enter_async_context(running_server(create_perception_app(
            PerceptionSettings(**common, data_dir=tmp / "perception", camera="files", scenes_dir=scenes)), timeout_s=30))
        urls["trainer"] = await stack.enter_async_context(
            running_server(create_trainer_app(trainer_settings(tmp, router)), timeout_s=60))
        # The ops service over all of them (g1 found by liveliness): its own edge, and what it
        # passes on from the gantry's services.
        urls["ops"] = await stack.enter_async_context(running_server(create_ops_app(
            OpsSettings(http_port=0, zenoh_connect=router, api_token=TOKEN, data_dir=tmp / "ops")), timeout_s=30))
        yield urls


def _run_operation(
    service: str, base_url: str, operation: Any, token: bool, failures: list[str], examples: int
) -> int:
    """Generated cases for one operation; returns how many were sent."""
    sent = 0
    headers = {"Authorization": f"Bearer {TOKEN}"} if token else {}

    # Valid and invalid data both: malformed bodies and parameters are where undocumented 400s hid.
    strategy = operation.as_strategy(GenerationMode.POSITIVE) | operation.as_strategy(GenerationMode.NEGATIVE)

    @hypothesis.settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                         phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @hypothesis.given(case=strategy)
    def run(case: Any) -> None:
        nonlocal sent
        if not token:
            case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
        response = case.call(base_url=base_url, headers=headers, timeout=30)
        sent += 1
        where = f"{service} {operation.method.upper()} {operation.path} ({'token' if token else 'no token'})"
        if response.status_code == 500:  # a documented 503 (a dependency down) is an answer; a 500 is a bug
            failures.append(f"{where}: 500 [{response.text[:200]}]")
        try:
            case.validate_response(response, checks=[status_code_conformance])
        except (Exception, BaseExceptionGroup) as exc:  # noqa: BLE001 - collected: one report for all
            failures.append(f"{where}: {str(exc).splitlines()[0]} [{response.status_code} {response.text[:200]}] "
                            f"request headers {dict(response.request.headers)}")

    run()
    return sent


def test_schemathesis_finds_no_undocumented_status_and_no_500_on_any_service(
    tmp_path: Path, zenoh_router: str, small_scenes: list[Any]
) -> None:
    async def scenario() -> tuple[list[str], dict[str, int], float]:
        failures: list[str] = []
        counts: dict[str, int] = {}
        slow: dict[str, float] = {}
        async with _services(tmp_path, zenoh_router, small_scenes[0]) as urls:
            t0 = time.perf_counter()
            for service, base_url in urls.items():
                schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
                for result in schema.get_all_operations():
                    operation = result.ok()
                    key = (service, operation.method.upper(), operation.path)
                    if key in SKIPPED:
                        continue
                    for token in (False, True):
                        if token and key in NO_TOKEN_ONLY:
                            continue
                        t_op = time.perf_counter()
                        n = await asyncio.to_thread(_run_operation, service, base_url, operation, token, failures,
                                                    FEW_EXAMPLES.get(key, EXAMPLES))
                        counts[service] = counts.get(service, 0) + n
                        slow[f"{key} {token}"] = time.perf_counter() - t_op
            print("slowest:", ", ".join(f"{k} {v:.1f} s" for k, v in sorted(slow.items(), key=lambda kv: -kv[1])[:5]))
            return failures, counts, time.perf_counter() - t0

    failures, counts, seconds = asyncio.run(scenario())
    print(f"\nschemathesis: {sum(counts.values())} requests ({counts}) in {seconds:.0f} s, {len(failures)} failures")
    assert set(counts) == {"sim", "motion", "grasp", "perception", "trainer", "ops"}
    assert not failures, "\n".join(failures[:40])
