"""The ops dashboard in a real browser (Debian's Chromium driven by Playwright) against the site
as `leafgrasp up --gantries 2` runs it: router, two gantries, the trainer and the ops service.

The page must list both gantries (found by liveliness, no list given), start a job over chosen
plants and show its cycles arriving, stop a gantry with its e-stop button (motion's own API says
stopped within 100 ms of the click) and show it, and keep every event across stream reconnects
(the ops service ends each stream after a few seconds here; the browser resumes by Last-Event-ID).
Each test saves a screenshot under runs/ops_dashboard/.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx
import pytest

from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.up import ensure_keys
from tests.support.ports import free_port_offset
from tests.support.stack_thread import StackThread
from tests.support.wait import wait_for

pytestmark = [pytest.mark.timeout(900), pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
SHOTS = Path(__file__).resolve().parents[2] / "runs" / "ops_dashboard"
SSE_MAX_STREAM_S = 4.0


@dataclass
class Site:
    layout: StackLayout
    ops: str
    motion: dict[str, str]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (scripts/setup.sh installs it)")
    # Ports apart from a site that may already run on the defaults on this machine.
    offset = free_port_offset(range(500, 1500, 100), gantries=2)
    root = tmp_path_factory.mktemp("ops_site")
    layout = StackLayout(root=root, gantries=2, port_offset=offset, extra_env={
        "LEAFGRASP_SIM_RENDER_SCALE": "0.5",  # two simulated cameras on two shared cores
        # A render can take longer than the default 5 s here when other work shares the cores.
        "LEAFGRASP_PERCEPTION_GRAB_TIMEOUT_S": "30",
        "LEAFGRASP_MOTION_CAPTURE_TIMEOUT_S": "40",
        "LEAFGRASP_MOTION_LEASE_PERIOD_S": "60",
        "LEAFGRASP_OPS_SSE_MAX_STREAM_S": str(SSE_MAX_STREAM_S),
    })
    ensure_keys(layout)
    stack = StackThread(stack_specs(layout), root / "stack.log")
    stack.start()
    try:
        ops = f"http://127.0.0.1:{layout.ops_port}"
        motion = {f"g{i}": f"http://127.0.0.1:{gantry_ports(i, offset).motion}" for i in (1, 2)}
        with httpx.Client(timeout=10.0) as client:
            def both_ready() -> object:
                try:
                    gantries = client.get(f"{ops}/v1/gantries").json()["gantries"]
                except httpx.HTTPError:
                    return False
                ready = {g["gantry_id"] for g in gantries if g["reachable"] and g["connected"]}
                return ready >= {"g1", "g2"} and ready
            wait_for(both_ready, 180, "ops to find both gantries with motion connected", interval_s=0.5)
        yield Site(layout, ops, motion)
    finally:
        stack.stop()
        SHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / "stack.log", SHOTS / "stack.log")  # what every process said, for a failure


@pytest.fixture(scope="module")
def browser(site: Site) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    args = ["--no-sandbox"] if os.geteuid() == 0 else []
    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=args, headless=True)
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture
def page(browser: object, site: Site) -> Iterator[object]:
    # A tablet in landscape.
    context = browser.new_context(viewport={"width": 1280, "height": 800})  # type: ignore[attr-defined]
    page = context.new_page()
    page.goto(site.ops + "/")
    yield page
    context.close()


def _motion_state(site: Site, gantry: str) -> dict:
    return httpx.get(f"{site.motion[gantry]}/v1/state", timeout=5.0).json()


def _wait_job_end(site: Site, gantry: str, job_id: str, timeout_s: float = 300) -> dict:
    def ended() -> object:
        job = httpx.get(f"{site.motion[gantry]}/v1/jobs/{job_id}", timeout=5.0).json()
        return job if job["status"] in ("done", "failed", "cancelled") else None
    return wait_for(ended, timeout_s, f"{gantry} job {job_id} to end", interval_s=0.5)


def test_page_lists_both_gantries(page: object, site: Site) -> None:
    page.wait_for_selector('[data-testid="gantry-g1"]', timeout=30_000)  # type: ignore[attr-defined]
    page.wait_for_selector('[data-testid="gantry-g2"]', timeout=30_000)  # type: ignore[attr-defined]
    # The e-stops are in the bar that stays on top: one per gantry and one for the site.
    for testid in ("estop-all", "estop-g1", "estop-g2"):
        assert page.locator(f'[data-testid="{testid}"]').is_visible(), testid  # type: ignore[attr-defined]
    page.wait_for_selector('[data-testid="choose-g1-A01"]')  # type: ignore[attr-defined]
    page.wait_for_selector('[data-testid="champion"]', timeout=30_000)  # type: ignore[attr-defined]
    page.screenshot(path=str(SHOTS / "lists_both.png"), full_page=True)  # type: ignore[attr-defined]


def test_start_job_from_page_sees_cycles(page: object, site: Site) -> None:
    page.wait_for_selector('[data-testid="job-form-g1"]', timeout=30_000)  # type: ignore[attr-defined]
    chosen = {"g1": ["A01", "A02"], "g2": ["A02", "A03"]}
    for gid, plants in chosen.items():
        for plant in plants:
            page.check(f'[data-testid="choose-{gid}-{plant}"]')  # type: ignore[attr-defined]
        page.click(f'[data-testid="start-{gid}"]')  # type: ignore[attr-defined]

    # The jobs exist on each gantry's motion, over exactly the chosen plants.
    def jobs_started() -> object:
        page_ = httpx.get(f"{site.ops}/v1/jobs", params={"limit": 10}, timeout=5.0).json()
        found = {j["gantry_id"]: j for j in page_["jobs"] if j["plants"] in (chosen["g1"], chosen["g2"])}
        return found if set(found) == {"g1", "g2"} else None
    jobs = wait_for(jobs_started, 30, "the page's jobs to be queued on both gantries", interval_s=0.3)
    for gid, job in jobs.items():
        assert job["plants"] == chosen[gid]

    # Cycles arrive on the page: the card's count and the history chart of each gantry.
    page.wait_for_function(  # type: ignore[attr-defined]
        """() => ['g1', 'g2'].every(g => {
              const count = document.querySelector(`[data-testid="cycles-${g}"]`);
              const chart = document.querySelector(`[data-testid="history-${g}"]`);
              return count && parseInt(count.textContent, 10) >= 1
                  && chart && parseInt(chart.dataset.cycles, 10) >= 1; })""",
        timeout=240_000)
    page.wait_for_selector('[data-testid="picture-g1"]', timeout=60_000)  # type: ignore[attr-defined]
    page.wait_for_selector('[data-testid="picture-g2"]', timeout=60_000)  # type: ignore[attr-defined]
    page.wait_for_function(  # type: ignore[attr-defined]
        "() => document.querySelectorAll('img[data-testid^=picture-]').length == 2 && "
        "[...document.querySelectorAll('img[data-testid^=picture-]')].every(i => i.complete && i.naturalWidth > 0)",
        timeout=30_000)
    page.screenshot(path=str(SHOTS / "two_gantries_mid_job.png"), full_page=True)  # type: ignore[attr-defined]

    for gid, job in jobs.items():
        final = _wait_job_end(site, gid, job["job_id"])
        # On two shared cores a cycle may fault (a camera frame too late): then the job fails, loudly.
        assert final["status"] == "done" or (final["status"] == "failed" and final["reason"]), final
        assert final["cycles"], final
        # The page shows every cycle of the finished job in the bed: each plant has an outcome.
        for cycle in final["cycles"]:
            sel = f'[data-testid="plant-{gid}-{cycle["plant_id"]}"][data-outcome="{cycle["outcome"]}"]'
            page.wait_for_selector(sel, state="attached", timeout=30_000)  # type: ignore[attr-defined]
    page.screenshot(path=str(SHOTS / "jobs_done.png"), full_page=True)  # type: ignore[attr-defined]

    # Jobs across gantries, a page at a time: every job once, newest first, filters applied.
    seen: list[tuple[str, str]] = []
    cursor = None
    while True:
        params = {"limit": 1, **({"cursor": cursor} if cursor else {})}
        body = httpx.get(f"{site.ops}/v1/jobs", params=params, timeout=10.0).json()
        seen += [(j["gantry_id"], j["job_id"]) for j in body["jobs"]]
        cursor = body["next_cursor"]
        if cursor is None:
            break
    everything = httpx.get(f"{site.ops}/v1/jobs", params={"limit": 500}, timeout=10.0).json()["jobs"]
    assert seen == [(j["gantry_id"], j["job_id"]) for j in everything] and len(seen) >= 2
    only_g2 = httpx.get(f"{site.ops}/v1/jobs", params={"gantry": "g2", "status": "done"}, timeout=10.0).json()
    assert only_g2["jobs"] and all(j["gantry_id"] == "g2" and j["status"] == "done" for j in only_g2["jobs"])
    bad = httpx.get(f"{site.ops}/v1/jobs", params={"cursor": "not-ours"}, timeout=10.0)
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "bad_cursor"
    unknown = httpx.post(f"{site.ops}/v1/gantries/g9/jobs", json={"plants": ["A01"]}, timeout=10.0)
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "unknown_gantry"
    no_plant = httpx.post(f"{site.ops}/v1/gantries/g1/jobs", json={"plants": ["Z99"]}, timeout=10.0)
    assert 400 <= no_plant.status_code < 500 and no_plant.json()["error"]["message"], no_plant.text


def test_estop_button_stops_the_gantry(page: object, site: Site) -> None:
    reply = httpx.post(f"{site.ops}/v1/gantries/g1/jobs", json={"plants": ["A03", "A04", "B01"]}, timeout=10.0)
    assert reply.status_code == 202, reply.text
    job_id = reply.json()["job_id"]
    wait_for(lambda: _motion_state(site, "g1").get("job_id") == job_id, 60, "the job to run", interval_s=0.2)
    page.wait_for_selector('[data-testid="estop-g1"]')  # type: ignore[attr-defined]
    assert not _motion_state(site, "g1")["estopped"]

    # The click's moment in the page (the browser's clock) and the moment motion latched (its
    # own API's `latch.at`): the e-stop is visible on motion's API from then on. Both clocks are
    # this machine's; the latency excludes the test harness's own overhead.
    page.evaluate("""document.addEventListener('click', e => {
        if (e.target.closest('[data-testid="estop-g1"]')) window.leafgraspClickMs = Date.now(); }, true)""")
    page.click('[data-testid="estop-g1"]')  # type: ignore[attr-defined]
    state = wait_for(lambda: (s := _motion_state(site, "g1"))["estopped"] and s, 2.0, "motion to say it is stopped",
                     interval_s=0.005)
    clicked_ms = page.evaluate("window.leafgraspClickMs")  # type: ignore[attr-defined]
    latched_ms = datetime.fromisoformat(state["latch"]["at"]).timestamp() * 1000
    latency_ms = latched_ms - clicked_ms
    print(f"e-stop click -> motion latched (API-visible): {latency_ms:.1f} ms")
    assert 0 <= latency_ms <= 100.0, latency_ms
    assert state["latch"]["kind"] == "estop" and state["latch"]["source"] in ("zenoh", "http"), state

    page.wait_for_selector('[data-testid="estopped-g1"]', timeout=5_000)  # type: ignore[attr-defined]
    assert page.locator('[data-testid="estop-g1"]').inner_text().endswith("STOPPED")  # type: ignore[attr-defined]
    # Only g1 stopped; its job failed with the e-stop as reason.
    assert not _motion_state(site, "g2")["estopped"]
    final = _wait_job_end(site, "g1", job_id, 60)
    assert final["status"] == "failed" and final["reason"], final
    page.screenshot(path=str(SHOTS / "estopped.png"), full_page=True)  # type: ignore[attr-defined]

    page.click('[data-testid="reset-g1"]')  # type: ignore[attr-defined]
    wait_for(lambda: not _motion_state(site, "g1")["estopped"], 10, "the reset to clear the latch", interval_s=0.1)
    page.wait_for_selector('[data-testid="running-g1"]', timeout=10_000)  # type: ignore[attr-defined]


def test_sse_reconnects_without_losing_events(page: object, site: Site) -> None:
    page.wait_for_function("() => window.leafgraspEvents && window.leafgraspEvents.opened >= 1",  # type: ignore[attr-defined]
                           timeout=30_000)
    job = httpx.post(f"{site.ops}/v1/gantries/g2/jobs", json={"plants": ["B02", "B03"]}, timeout=10.0).json()
    # Events flow (jobs, cycles, plans) while the ops service ends the stream every few seconds.
    page.wait_for_function("() => window.leafgraspEvents.reconnects >= 3",  # type: ignore[attr-defined]
                           timeout=int(10 * SSE_MAX_STREAM_S * 1000) + 60_000)
    _wait_job_end(site, "g2", job["job_id"])
    # One more reconnect after the job's last events, so they were seen across a break too.
    before = page.evaluate("window.leafgraspEvents.reconnects")  # type: ignore[attr-defined]
    page.wait_for_function(f"() => window.leafgraspEvents.reconnects > {before}",  # type: ignore[attr-defined]
                           timeout=int(SSE_MAX_STREAM_S * 1000) + 30_000)
    seen = page.evaluate("window.leafgraspEvents")  # type: ignore[attr-defined]
    ids = seen["ids"]
    # The job's events (queued, running, its cycles and plans, its end) came over several streams.
    assert len(ids) >= 4 and len(set(seen["streams"])) >= 2, seen
    assert ids == sorted(set(ids)), "an event came twice or out of order"
    assert ids == list(range(ids[0], ids[-1] + 1)), f"events lost across reconnects: {ids}"

    # The page saw exactly what the server numbered: a fresh client resuming from the first id
    # gets the same ids (the server's ring, not the page, is the record).
    with httpx.Client(timeout=5.0) as client, client.stream(
            "GET", f"{site.ops}/v1/events", headers={"Last-Event-ID": str(ids[0] - 1)}) as stream:
        replayed: list[int] = []
        for line in stream.iter_lines():
            if line.startswith("id: "):
                replayed.append(int(line[4:]))
                if replayed[-1] >= ids[-1]:
                    break
    assert replayed[: len(ids)] == ids
    page.screenshot(path=str(SHOTS / "after_reconnects.png"), full_page=True)  # type: ignore[attr-defined]
