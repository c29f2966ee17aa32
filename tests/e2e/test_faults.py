"""The fault matrix: the site as `leafgrasp up` runs it (router, one gantry's sim, perception,
grasp and motion, the trainer and ops, real processes on a port offset) taken through the
faults of issue 12, one after the other on ONE stack (bringing it up is most of the cost).

Each case injects one fault, asserts the safe state (refused, e-stopped or failed with a
reason, readiness false where a dependency is gone), measures the recovery (seconds from the
fault's end until readiness is back and work resumes) and that no label is lost: every
outcome motion executed (cycles `sampled` / `empty` in its job records) is in grasp's sample
log as a labelled sample and pulled by the trainer, once each (the three counts are equal
after every case). The next case's job is the proof that the previous one left the stack
working. The measured table is printed and written to runs/fault_matrix/ (BENCHMARKS.md
"Fault matrix" is that table).

How each fault is injected, and why that is honest:
- router, grasp, motion: SIGKILL of the real process; the supervisor restarts it as `up` does.
- serial unplug: the sim's `POST /v1/devices/{device}/unplug` closes the emulator's pty (the
  client's port fails as on a cable pull, its path goes away) and plugs a fresh one in later.
- a full disk: the data folders of grasp (sample log), motion (job store + outbox) and the
  trainer (site dataset) are each a size-limited tmpfs, filled up with a file until the
  kernel answers ENOSPC, freed by deleting it. Mounting needs CAP_SYS_ADMIN: where it is not
  permitted that case is skipped with the reason (never faked by patching SQLite).
- releases: what the trainer really published, replayed after a newer one, cut short, and a
  release padded past the caps, put on the release key with the trainer's own credentials
  (a stranger is refused by the router's ACL already: tests/integration/test_zenoh_lockdown.py).
- decompression bomb: a ~100 KB scene message whose PNG decodes to 100 MB, put on the scene
  key with perception's credentials (the one sender the ACL allows there).
- clock jump: grasp's wall clock (`time.time`) stepped 30 days ahead mid-job through
  tests/support/clock_shift/sitecustomize.py; the monotonic clock cannot be stepped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import signal
import sqlite3
import struct
import subprocess
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from services.motion.config import MotionSettings
from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.up import ensure_keys
from shared.zenoh_io.access import load_credentials
from shared.zenoh_io.keys import SiteTopic, Topic, key_for, site_key
from shared.zenoh_io.session import client_config, open_session
from tests.support.ports import free_port_offset
from tests.support.stack_thread import StackThread

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "runs" / "fault_matrix"
CLOCK_SHIFT_PATH = REPO / "tests" / "support" / "clock_shift"
GID = "g1"
TMPFS_BYTES = 48 * 1024 * 1024
LABELLED = ("sampled", "empty")


class _Tmpfs:
    """A size-limited tmpfs at `path` that can be filled to ENOSPC and freed again."""

    def __init__(self, path: Path, size_bytes: int) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes},mode=0755", "tmpfs", str(path)],
                              capture_output=True, text=True)
        self.mounted = proc.returncode == 0
        self.why_not = None if self.mounted else (proc.stderr.strip() or f"mount exited {proc.returncode}")
        self._filler = path / ".fault-matrix-filler"

    def fill(self) -> int:
        """Take every free block; returns the bytes written (the kernel said ENOSPC after them).

        First each SQLite database here is checkpointed with its WAL truncated (what SQLite does
        itself when its last connection closes): otherwise a store keeps writing into the WAL
        blocks it already holds, and whether a full disk shows in one job depends on how large
        its WAL happened to be. After this, its next commit needs a new block, as on a disk that
        filled up right after a checkpoint."""
        for wal in self.path.rglob("*-wal"):
            db = sqlite3.connect(wal.with_name(wal.name[: -len("-wal")]), timeout=30)
            try:
                busy, _, _ = db.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
                assert busy == 0, f"{wal}: the checkpoint could not truncate the WAL (a reader held it)"
            finally:
                db.close()
        written = 0
        chunk = b"\0" * (1 << 20)
        with open(self._filler, "ab", buffering=0) as f:
            for size in (1 << 20, 4096, 512, 1):
                try:
                    while True:
                        written += f.write(chunk[:size])
                except OSError as exc:
                    assert exc.errno == 28, exc  # ENOSPC, nothing else
        return written

    def free(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._filler.unlink()

    def unmount(self) -> None:
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@dataclass
class Site:
    layout: StackLayout
    stack: StackThread
    http: httpx.Client
    motion: str
    grasp: str
    perception: str
    sim: str
    trainer: str
    disks: dict[str, _Tmpfs]
    clock_shift: Path
    jobs: list[str] = field(default_factory=list)  # every job this module submitted


@dataclass
class Row:
    fault: str
    behaviour: str
    recovery_s: float | None
    labels_lost: int | None
    note: str = ""


ROWS: list[Row] = []


def _record(row: Row) -> None:
    ROWS.append(row)
    print(f"\nFAULT MATRIX | {row.fault} | {row.behaviour} | "
          f"{'—' if row.recovery_s is None else f'{row.recovery_s:.1f} s'} | "
          f"{'—' if row.labels_lost is None else row.labels_lost} | {row.note}", flush=True)


def _write_table() -> None:
    if not ROWS:
        return
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "fault_matrix.json").write_text(json.dumps([dataclasses.asdict(r) for r in ROWS], indent=2))
    lines = ["| Fault | What the system did | Recovery | Labels lost |", "|---|---|---|---|"]
    for r in ROWS:
        rec = "—" if r.recovery_s is None else f"{r.recovery_s:.1f} s"
        lost = "—" if r.labels_lost is None else str(r.labels_lost)
        lines.append(f"| {r.fault} | {r.behaviour}{(' ' + r.note) if r.note else ''} | {rec} | {lost} |")
    (OUT / "fault_matrix.md").write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(lines), flush=True)


def _poll(predicate: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.25) -> Any:
    """Wait on a condition; a service that is down (connection refused) is "not yet"."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while True:
        try:
            last = predicate()
            if last:
                return last
        except (httpx.HTTPError, OSError, ValueError, KeyError) as exc:
            last = exc
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {last!r})")
        time.sleep(interval_s)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    offset = free_port_offset(range(1600, 3000, 100), gantries=1)
    root = tmp_path_factory.mktemp("fault_site")
    clock_shift = root / "grasp_clock_shift_s"
    clock_shift.write_text("0")
    layout = StackLayout(root=root, gantries=1, port_offset=offset, extra_env={
        "LEAFGRASP_SIM_RENDER_SCALE": "0.5",  # the simulated camera at half resolution on two shared cores
    })
    ensure_keys(layout)
    disks = {
        "grasp": _Tmpfs(layout.gantry_dir(GID) / "grasp", TMPFS_BYTES),
        "motion": _Tmpfs(layout.gantry_dir(GID) / "motion", TMPFS_BYTES),
        "trainer": _Tmpfs(root / "trainer", TMPFS_BYTES),
    }
    specs = []
    for spec in stack_specs(layout):
        if spec.name == f"{GID}-grasp":
            # Prune every second (the clock-jump case), on a wall clock the test can step.
            env = {**spec.env, "LEAFGRASP_GRASP_PRUNE_INTERVAL_S": "1",
                   "LEAFGRASP_TEST_CLOCK_SHIFT_FILE": str(clock_shift),
                   "PYTHONPATH": os.pathsep.join([str(CLOCK_SHIFT_PATH), str(REPO), os.environ.get("PYTHONPATH", "")])}
            spec = dataclasses.replace(spec, env=env)
        specs.append(spec)
    OUT.mkdir(parents=True, exist_ok=True)
    stack = StackThread(specs, OUT / "stack.log", max_restarts=20)
    ports = gantry_ports(1, offset)
    base = "http://127.0.0.1"
    try:
        t0 = time.monotonic()
        stack.start()
        http = httpx.Client(timeout=30.0)
        s = Site(layout, stack, http, f"{base}:{ports.motion}", f"{base}:{ports.grasp}", f"{base}:{ports.perception}",
                 f"{base}:{ports.sim}", f"{base}:{layout.trainer_port}", disks, clock_shift)
        for url in (s.perception, s.grasp, s.motion, s.trainer):
            _poll(lambda url=url: http.get(f"{url}/readyz").status_code == 200, 120, f"{url} ready")
        print(f"\nfault-matrix stack ready in {time.monotonic() - t0:.1f} s (port offset {offset})", flush=True)
        yield s
        http.close()
    finally:
        stack.stop()
        for disk in disks.values():
            disk.free()
            disk.unmount()
        _write_table()


# ---- what the cases share ------------------------------------------------------------------


def _ready(s: Site, url: str) -> dict[str, bool]:
    r = s.http.get(f"{url}/readyz")
    checks: dict[str, bool] = r.json()["checks"]
    return checks


def _is_ready(s: Site, url: str) -> bool:
    return s.http.get(f"{url}/readyz").status_code == 200


def _job(s: Site, job_id: str) -> dict[str, Any]:
    job: dict[str, Any] = s.http.get(f"{s.motion}/v1/jobs/{job_id}").json()
    return job


def _submit(s: Site, plants: list[str]) -> str:
    state = s.http.get(f"{s.motion}/v1/state").json()
    if state["estopped"]:  # a device fault before latched the machine: an operator resets it
        assert s.http.post(f"{s.motion}/v1/reset").status_code == 200
    reply = s.http.post(f"{s.motion}/v1/jobs", json={"plants": plants})
    assert reply.status_code == 202, reply.text
    job_id: str = reply.json()["job_id"]
    s.jobs.append(job_id)
    return job_id


def _started(s: Site, job_id: str) -> dict[str, Any]:
    return _poll(lambda: (j := _job(s, job_id))["status"] == "running" and j, 120, f"job {job_id} running")


def _finished(s: Site, job_id: str, timeout_s: float = 180) -> dict[str, Any]:
    return _poll(lambda: (j := _job(s, job_id))["status"] in ("done", "failed", "cancelled") and j,
                 timeout_s, f"job {job_id} to end", interval_s=0.5)


def _plants(s: Site) -> list[str]:
    bed = s.http.get(f"{s.motion}/v1/bed").json()["plants"]
    return [p["plant_id"] for p in bed]


def _pick(s: Site, start: int, n: int) -> list[str]:
    """`n` plants of the bed from `start` on (wrapping): each case visits plants of its own."""
    plants = _plants(s)
    return [plants[(start + i) % len(plants)] for i in range(n)]


def _labelled_at_motion(s: Site) -> int:
    total = 0
    for job_id in s.jobs:
        total += sum(1 for c in _job(s, job_id)["cycles"] if c["outcome"] in LABELLED)
    return total


def _counts(s: Site) -> tuple[int, int, int]:
    motion = _labelled_at_motion(s)
    grasp = s.http.get(f"{s.grasp}/v1/samples/stats").json()["labelled_samples"]
    trainer = s.http.get(f"{s.trainer}/v1/gantries").json()["total_samples"]
    return motion, grasp, trainer


def _conserved(s: Site, timeout_s: float = 90) -> tuple[int, float]:
    """Wait until every label motion executed is in grasp's log and in the trainer's dataset;
    returns (labels, seconds it took). Fails with the three counts when they never agree."""
    t0 = time.monotonic()
    try:
        motion, _, _ = _poll(lambda: (c := _counts(s))[0] == c[1] == c[2] and c, timeout_s,
                             "motion's labels == grasp's labelled samples == the trainer's samples")
    except AssertionError:
        motion, grasp, trainer = _counts(s)
        raise AssertionError(f"labels not conserved: motion executed {motion}, grasp labelled {grasp}, "
                             f"trainer pulled {trainer}") from None
    return motion, time.monotonic() - t0


def _lost(s: Site) -> int:
    motion, grasp, trainer = _counts(s)
    return max(motion - grasp, motion - trainer, 0)


def _metric(s: Site, url: str, name: str, labels: str = "") -> float:
    text = s.http.get(f"{url}/metrics").text
    pattern = re.escape(name) + (re.escape("{" + labels + "}") if labels else r"(?:\{\})?") + r" (?P<v>[0-9.e+-]+)"
    m = re.search(r"^" + pattern + r"$", text, re.M)
    return float(m.group("v")) if m else 0.0


def _session(s: Site, service: str, gantry_id: str | None = None) -> Any:
    creds = load_credentials(s.layout.zenoh_credentials(service, gantry_id))
    return open_session(client_config(f"tcp/127.0.0.1:{s.layout.router_port}", connect_timeout_ms=10_000,
                                      credentials=creds))


# ---- the cases, in the order they run ------------------------------------------------------


def test_releases_replayed_truncated_oversized_are_refused(site: Site) -> None:
    s = site
    import zenoh

    _poll(lambda: s.http.get(f"{s.grasp}/v1/model").json()["source"] == "release", 90, "grasp serving a release")
    before = s.http.get(f"{s.grasp}/v1/model").json()
    grasp_session = _session(s, "grasp", GID)
    trainer_session = _session(s, "trainer")
    try:
        # What the trainer published: the release grasp serves (its `latest` queryable).
        replies = list(grasp_session.get(site_key(SiteTopic.MODELS_GRASPCNN_LATEST), timeout=20.0))
        old = next(r.ok.payload.to_bytes() for r in replies if r.ok is not None)
        # A newer release (the trainer deploys its champion again: the next sequence).
        champion = s.http.get(f"{s.trainer}/v1/models").json()["champion"]
        deployed = s.http.post(f"{s.trainer}/v1/models/{champion}/deploy")
        assert deployed.status_code == 200, deployed.text
        _poll(lambda: s.http.get(f"{s.grasp}/v1/model").json()["sequence"] > before["sequence"], 60,
              "grasp serving the newer release")
        served = s.http.get(f"{s.grasp}/v1/model").json()

        def offered(payload: bytes, reason_in: tuple[str, ...], what: str) -> dict[str, Any]:
            rejected = s.http.get(f"{s.grasp}/v1/model").json()["rejected_total"]
            # BLOCK: a 65 MiB put with Zenoh's default congestion control (DROP) is lost in the
            # transport on this machine (measured: never delivered within 20 s; BLOCK: 1.3 s), and
            # a sender who wants it to arrive picks BLOCK.
            trainer_session.put(site_key(SiteTopic.MODELS_GRASPCNN), payload,
                                congestion_control=zenoh.CongestionControl.BLOCK)
            info = _poll(lambda: (i := s.http.get(f"{s.grasp}/v1/model").json())["rejected_total"] > rejected and i,
                         60, f"grasp refusing the {what} release")
            assert info["last_rejection_reason"].split(":")[0] in reason_in, info
            assert info["sequence"] == served["sequence"] and info["version"] == served["version"], info
            assert _is_ready(s, s.grasp)
            return info

        replay = offered(old, ("replayed",), "replayed")
        assert replay["replays_rejected"] >= 1
        truncated = offered(old[: len(old) // 2], ("malformed",), "truncated")
        # Padded past the caps: 65 MiB of model bytes (the wire's decoded-bytes cap and the slot's
        # model cap are 64 MiB); whichever check meets it first refuses it.
        from shared.messages import ModelRelease
        from shared.wire import decode, encode

        header, _ = decode(old, ModelRelease)
        huge = encode(header, arrays={"model": np.zeros(65 * 1024 * 1024, np.uint8)})
        oversized = offered(huge, ("malformed", "too_large"), "oversized")
    finally:
        with contextlib.suppress(zenoh.ZError):
            grasp_session.close()
            trainer_session.close()
    _record(Row("Release replayed (older sequence after a newer one)",
                f"refused: {replay['last_rejection_reason'][:110]}; served sequence {served['sequence']} unchanged; "
                "readiness true", None, _lost(s)))
    _record(Row("Release truncated (half the wire bytes)",
                f"refused: {truncated['last_rejection_reason'][:110]}; served model unchanged", None, _lost(s)))
    _record(Row("Release oversized (65 MiB model)",
                f"refused: {oversized['last_rejection_reason'][:110]}; served model unchanged", None, _lost(s),
                note=f"({len(huge) / 2**20:.0f} MiB on the wire)"))


def _png_bomb(width: int, height: int) -> bytes:
    """A valid greyscale PNG of zeros: ~100 KB that inflates to width × height bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    packer = zlib.compressobj(9)
    row = bytes(width + 1)  # filter byte 0 + the row
    body = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def _bomb_like(scene: bytes, png: bytes, shape: tuple[int, int]) -> bytes:
    """`scene`'s wire header (schema and a valid scene model, so only the caps can refuse it) with
    its arrays replaced by one PNG image entry of `shape` whose bytes are `png`."""
    magic, length = struct.unpack_from("<4sI", scene)
    header = json.loads(scene[8 : 8 + length])
    header["arrays"] = [{"name": "depth_m", "dtype": "|u1", "shape": list(shape), "offset": 0,
                         "nbytes": len(png), "encoding": "png"}]
    raw = json.dumps(header).encode()
    return struct.pack("<4sI", magic, len(raw)) + raw + png


def test_a_decompression_bomb_on_the_scene_key_is_refused_before_decoding(site: Site) -> None:
    """Also the baseline: one job before any fault, whose scene gives the bomb a valid header."""
    s = site
    import zenoh

    listener = _session(s, "grasp", GID)
    scenes = listener.declare_subscriber(key_for(GID, Topic.PERCEPTION_SCENE))
    try:
        job_id = _submit(s, _pick(s, 0, 1))
        scene = _poll(lambda: (sample := scenes.try_recv()) is not None and sample.payload.to_bytes(), 180,
                      "a scene on the wire")
        baseline = _finished(s, job_id)
    finally:
        with contextlib.suppress(zenoh.ZError):
            scenes.undeclare()
            listener.close()
    assert baseline["status"] == "done", baseline
    labels, _ = _conserved(s)
    png = _png_bomb(10_000, 10_000)
    bomb = _bomb_like(scene, png, (10_000, 10_000))
    assert len(bomb) < 200_000  # ~100 KB on the wire, 100 MB decoded
    grasp_pid = s.stack.pid(f"{GID}-grasp")
    rss_before = _rss_kib(grasp_pid)
    rejected = _metric(s, s.grasp, "leafgrasp_scenes_rejected_total")
    session = _session(s, "perception", GID)
    try:
        t0 = time.monotonic()
        session.put(key_for(GID, Topic.PERCEPTION_SCENE), bomb)
        _poll(lambda: _metric(s, s.grasp, "leafgrasp_scenes_rejected_total") > rejected, 30, "grasp refusing the bomb")
        refused_s = time.monotonic() - t0
    finally:
        with contextlib.suppress(zenoh.ZError):
            session.close()
    rss_after = _rss_kib(grasp_pid)
    assert s.stack.pid(f"{GID}-grasp") == grasp_pid and _is_ready(s, s.grasp)
    assert rss_after - rss_before < 50 * 1024, (rss_before, rss_after)  # the 100 MB were never allocated
    _record(Row("None (baseline job)", f"job done: {[c['outcome'] for c in baseline['cycles']]}", None, _lost(s),
                note=f"({labels} labels)"))
    _record(Row(f"Decompression bomb ({len(bomb) // 1024} KB scene message whose PNG inflates to 100 MB)",
                f"refused before decoding (scenes_rejected +1 within {refused_s:.2f} s); grasp RSS "
                f"{rss_before // 1024} → {rss_after // 1024} MiB; same process, still ready", None, _lost(s)))


def _rss_kib(pid: int | None) -> int:
    assert pid is not None
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _kill_mid_job(s: Site, child: str, plants: list[str], *, after_cycles: int = 0) -> tuple[dict[str, Any], float, float]:
    """Start a job, SIGKILL `child` once the job runs (and `after_cycles` cycles are recorded),
    wait for the supervisor's restart; returns (the job at its end, seconds until the child was
    ready again, seconds until the supervisor had it running again)."""
    job_id = _submit(s, plants)
    _started(s, job_id)
    if after_cycles:
        _poll(lambda: len(_job(s, job_id)["cycles"]) >= after_cycles, 180, f"{after_cycles} cycle(s) recorded")
    pid = s.stack.pid(child)
    assert pid is not None
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    _poll(lambda: (p := s.stack.pid(child)) is not None and p != pid and s.stack.alive(child), 60, f"{child} restarted")
    respawned = time.monotonic() - t_kill
    url = {"router": None, f"{GID}-grasp": s.grasp, f"{GID}-motion": s.motion}[child]
    if url is not None:
        _poll(lambda: _is_ready(s, url), 120, f"{child} ready again")
    else:  # the router: ready means every client is back on it
        _poll(lambda: all(_is_ready(s, u) for u in (s.grasp, s.trainer)), 120, "clients back on the router")
    ready_s = time.monotonic() - t_kill
    return _finished(s, job_id), ready_s, respawned


def test_router_kill_and_restart_mid_job(site: Site) -> None:
    s = site
    job, ready_s, respawned = _kill_mid_job(s, "router", _pick(s, 1, 2), after_cycles=1)
    assert job["status"] in ("done", "failed"), job
    if job["status"] == "failed":
        assert job["reason"], job
    faults = [c for c in job["cycles"] if c["outcome"] == "fault"]
    labels, join_s = _conserved(s)
    _record(Row("Zenoh router SIGKILL mid-job, as the second plant's cycle starts (restarted by the supervisor)",
                f"job {job['status']}: {[c['outcome'] for c in job['cycles']]}"
                + (f" (fault: {faults[0]['reason'][:80]})" if faults else "")
                + f"; router back in {respawned:.1f} s",
                ready_s, _lost(s), note=f"({labels} labels so far, all joined {join_s:.1f} s after the job ended)"))


def test_grasp_kill_9_mid_job(site: Site) -> None:
    s = site
    job, ready_s, _ = _kill_mid_job(s, f"{GID}-grasp", _pick(s, 3, 1))
    assert job["status"] in ("done", "failed"), job
    assert job["status"] == "done" or job["reason"], job
    labels, join_s = _conserved(s)
    _record(Row("grasp SIGKILL mid-job (homing; the plan is asked while grasp restarts)",
                f"job {job['status']}: {[c['outcome'] + (': ' + c['reason'][:60] if c['outcome'] == 'fault' else '') for c in job['cycles']]}",
                ready_s, _lost(s), note=f"(grasp restarted from its sample log; {labels} labels conserved)"))


def test_motion_kill_9_mid_job_recovers_its_job_store_and_outbox(site: Site) -> None:
    s = site
    job_id = _submit(s, _pick(s, 4, 2))
    # Mid-job with a label just executed: kill as soon as the first cycle is recorded.
    _poll(lambda: len(_job(s, job_id)["cycles"]) >= 1, 180, "the first cycle recorded")
    pid = s.stack.pid(f"{GID}-motion")
    assert pid is not None
    # Killed mid-move: as the job's cycle for the second plant travels there (at travel feed).
    _poll(lambda: _gantry(s)["state"] == "Run", 60, "the gantry moving", interval_s=0.02)
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    # What the controller does with nobody on the host: grbl has no host watchdog, so whatever
    # motion had queued before it died still runs (the heartbeat lease lived in that process).
    # The driver keeps that below `max_queued_travel_mm`; the state is read right after the kill.
    at_kill = _gantry(s)
    _poll(lambda: s.stack.pid(f"{GID}-motion") not in (None, pid) and s.stack.alive(f"{GID}-motion"), 60,
          "motion restarted")
    _poll(lambda: _is_ready(s, s.motion), 120, "motion ready again")
    ready_s = time.monotonic() - t_kill
    at_ready = _gantry(s)
    linear = [a for a in at_kill["position"] if a in "XYZU"]
    moved_mm = math.dist([at_ready["position"][a] for a in linear], [at_kill["position"][a] for a in linear])
    bound_mm = MotionSettings.model_fields["gantry_max_queued_travel_mm"].default
    assert moved_mm <= bound_mm + 1.0, f"{moved_mm:.0f} mm after the kill, above the {bound_mm:g} mm bound"
    job = _finished(s, job_id, 30)
    # The job the dead process ran is failed with a reason at start-up, never left `running`.
    assert job["status"] == "failed" and job["reason"], job
    state = s.http.get(f"{s.motion}/v1/state").json()
    assert not state["homed"] or state["connected"], state
    labels, join_s = _conserved(s)
    outbox = s.http.get(f"{s.motion}/v1/outbox").json()
    assert outbox["pending"] == 0 and outbox["dead"] == 0, outbox
    _record(Row("motion SIGKILL mid-job (restarted)",
                f"the interrupted job failed at restart ({job['reason'][:70]}); cycles kept: "
                f"{[c['outcome'] for c in job['cycles']]}; outbox drained. The controller was "
                f"{at_kill['state']} at the kill and {at_ready['state']} when motion was back, {moved_mm:.0f} mm "
                f"further: what was queued ran on with nobody on the host, within the driver's {bound_mm:g} mm "
                "bound on queued travel (grbl has no host watchdog)", ready_s, _lost(s),
                note=f"({labels} labels conserved)"))


def _gantry(s: Site) -> dict[str, Any]:
    return s.http.get(f"{s.sim}/v1/world", params={"attempts_limit": 0}).json()["gantry"]


def _unplug(s: Site, devices: tuple[str, ...], duration_s: float, label: str, *, after_a_cycle: bool) -> None:
    job_id = _submit(s, _pick(s, 6 if duration_s < 5 else 8, 2))
    if after_a_cycle:  # the cable goes while the gantry works on the second plant
        _poll(lambda: len(_job(s, job_id)["cycles"]) >= 1, 180, "the first cycle recorded")
    else:  # while the job prepares the machine (homing, opening the fingers)
        _started(s, job_id)
    t0 = time.monotonic()
    for device in devices:
        r = s.http.post(f"{s.sim}/v1/devices/{device}/unplug", json={"duration_s": duration_s})
        assert r.status_code == 200, r.text
    # Safe state: the job stops, readiness says which port is away.
    checks = _poll(lambda: (c := _ready(s, s.motion)) and all(c[f"{d}_serial"] is False for d in devices) and c,
                   10, "motion readiness false for the unplugged ports")
    job = _finished(s, job_id, 60)
    assert job["status"] in ("failed", "done"), job
    state = s.http.get(f"{s.motion}/v1/state").json()
    replug_at = t0 + duration_s
    _poll(lambda: all(_ready(s, s.motion)[f"{d}_serial"] for d in devices), duration_s + 30, "ports reconnected")
    recovery_s = time.monotonic() - replug_at
    assert recovery_s >= -0.5, "readiness came back before the cable did"
    # The controller powered up again with the cable: unhomed, so nothing moves before homing.
    assert not s.http.get(f"{s.motion}/v1/state").json()["homed"]
    labels, _ = _conserved(s)
    _record(Row(label,
                f"job {job['status']} ({(job.get('reason') or '')[:70]}); readiness false "
                f"({', '.join(k for k, v in checks.items() if not v)}); estopped={state['estopped']}; "
                "reconnected by itself after the replug", recovery_s, _lost(s),
                note=f"(recovery measured from the replug; {labels} labels conserved)"))


def test_serial_unplug_for_2_s_mid_job(site: Site) -> None:
    _unplug(site, ("gantry", "gripper"), 2.0, "Serial unplug 2 s (gantry + gripper) mid-job, after its first cycle",
            after_a_cycle=True)


def test_serial_unplug_for_15_s_mid_job(site: Site) -> None:
    _unplug(site, ("gantry", "gripper"), 15.0, "Serial unplug 15 s (gantry + gripper) while the job prepares the "
            "machine", after_a_cycle=False)


def _disks(s: Site, *names: str) -> list[_Tmpfs]:
    missing = {n: s.disks[n].why_not for n in names if not s.disks[n].mounted}
    if missing:
        _record(Row(f"Full disk ({', '.join(names)})", "not injected", None, None,
                    note=f"a size-limited tmpfs cannot be mounted here: {missing}"))
        pytest.skip(f"a size-limited tmpfs cannot be mounted here: {missing}")
    return [s.disks[n] for n in names]


def _when_ready(s: Site, urls: dict[str, str], t0: float, timeout_s: float) -> dict[str, float]:
    """Seconds from `t0` until each service's readiness was back (polled together)."""
    back: dict[str, float] = {}
    deadline = time.monotonic() + timeout_s
    while len(back) < len(urls):
        for name, url in urls.items():
            if name not in back:
                with contextlib.suppress(httpx.HTTPError):
                    if _is_ready(s, url):
                        back[name] = time.monotonic() - t0
        assert time.monotonic() < deadline, f"readiness not back within {timeout_s:g} s: {set(urls) - set(back)}"
        time.sleep(0.25)
    return back


def test_a_full_disk_under_motions_stores_and_the_trainers_dataset(site: Site) -> None:
    """Motion's job store + outbox and the trainer's site dataset full while a job samples: the
    outcomes wait in motion's memory and are delivered to grasp from there; the trainer's pages
    fail and stay on the gantry; nothing is lost once the disks take writes again."""
    s = site
    disks = _disks(s, "motion", "trainer")
    before = _counts(s)
    job_id = _submit(s, _pick(s, 10, 1))
    _started(s, job_id)
    filled = {d.path.name: d.fill() for d in disks}
    t_full = time.monotonic()
    # Once a cycle's record or outcome fails to write, motion says so. (Which of its two stores
    # shows it first, and for how long, depends on what each had to write: a store whose write
    # went through after a few freed kilobytes turns writable again, as on a real disk.)
    motion_checks = _poll(lambda: ((c := _ready(s, s.motion))["job_store_writable"] is False
                                   or c["outbox_writable"] is False) and c, 180, "motion readiness: a store unwritable")
    job = _finished(s, job_id, 180)
    executed = sum(1 for c in job["cycles"] if c["outcome"] in LABELLED)
    assert executed > 0, job  # the case is about labels made while the disks are full
    # Grasp got every outcome from motion's memory; the trainer could not store the page.
    grasp_during = _poll(lambda: (g := _counts(s)[1]) == before[1] + executed and g, 60,
                         "grasp labelling the outcomes motion holds in memory")
    _poll(lambda: not _ready(s, s.trainer)["dataset_writable"], 60, "trainer readiness: dataset unwritable")
    trainer_during = _counts(s)[2]
    assert trainer_during == before[2], (trainer_during, before)
    full_s = time.monotonic() - t_full
    t_free = time.monotonic()
    for disk in disks:
        disk.free()
    back = _when_ready(s, {"motion": s.motion, "trainer": s.trainer}, t_free, 90)
    labels, join_s = _conserved(s)
    assert labels == before[0] + executed
    _record(Row("Full disk (ENOSPC) under motion's job store + outbox and the trainer's site dataset, mid-job",
                f"job {job['status']} {[c['outcome'] for c in job['cycles']]}; motion readiness false "
                f"({', '.join(k for k, v in motion_checks.items() if not v)}), outcomes delivered from memory: grasp labelled {grasp_during - before[1]} of {executed}; "
                f"trainer readiness false, pulled {trainer_during - before[2]} while full (pages stay on the gantry)",
                max(back.values()) + join_s, _lost(s),
                note=f"(full {full_s:.0f} s; after the free: motion ready {back['motion']:.1f} s, trainer "
                     f"{back['trainer']:.1f} s (its pull backoff), every label in the trainer {join_s:.1f} s later; "
                     f"filled {', '.join(f'{k} {v // 2**20} MiB' for k, v in filled.items())})"))


def test_a_full_disk_under_grasps_sample_log(site: Site) -> None:
    """Grasp's sample log full mid-job: a plan whose candidates cannot be recorded is not served
    (a grasp from it could never be labelled) and motion executes nothing; readiness false. Freed
    while the cycle still retries, the next try gets a recorded plan and the label is kept."""
    s = site
    (disk,) = _disks(s, "grasp")
    before = _counts(s)
    refused_before = _metric(s, s.grasp, "leafgrasp_plans_unrecorded_total")
    job_id = _submit(s, _pick(s, 12, 1))
    _started(s, job_id)
    world = f"{s.sim}/v1/world"
    attempts_before = sum(s.http.get(world, params={"attempts_limit": 0}).json()["attempts_by_outcome"].values())
    filled = disk.fill()
    t_full = time.monotonic()
    _poll(lambda: not _ready(s, s.grasp)["sample_log_writable"], 120, "grasp readiness: sample log unwritable")
    _poll(lambda: _metric(s, s.grasp, "leafgrasp_plans_unrecorded_total") > refused_before, 60,
          "grasp refusing a plan it cannot record")
    assert _job(s, job_id)["cycles"] == []  # nothing executed from the refused plan
    attempts_full = sum(s.http.get(world, params={"attempts_limit": 0}).json()["attempts_by_outcome"].values())
    assert attempts_full == attempts_before  # the fingers never closed while the log was full
    full_s = time.monotonic() - t_full
    t_free = time.monotonic()
    disk.free()
    back = _when_ready(s, {"grasp": s.grasp}, t_free, 60)
    job = _finished(s, job_id, 180)
    resumed_s = time.monotonic() - t_free
    refused = _metric(s, s.grasp, "leafgrasp_plans_unrecorded_total") - refused_before
    executed = sum(1 for c in job["cycles"] if c["outcome"] in LABELLED)
    labels, join_s = _conserved(s)
    assert labels == before[0] + executed
    _record(Row("Full disk (ENOSPC) under grasp's sample log, mid-job",
                f"readiness false; {refused:.0f} plan(s) it could not record refused (503), motion executed none "
                f"(the sim's grasp attempts stayed at {attempts_full}); after the free the "
                f"cycle's retry got a recorded plan: job {job['status']} {[c['outcome'] for c in job['cycles']]}",
                resumed_s + join_s, _lost(s),
                note=f"(full {full_s:.0f} s; grasp ready {back['grasp']:.1f} s after the free (its 1 s probe), the "
                     f"job done {resumed_s:.1f} s after; filled {filled // 2**20} MiB)"))


def test_a_wall_clock_jump_prunes_no_pending_candidate(site: Site) -> None:
    s = site
    pruned_before = s.http.get(f"{s.grasp}/v1/samples/stats").json()
    job_id = _submit(s, _pick(s, 14, 1))
    _started(s, job_id)
    _poll(lambda: s.http.get(f"{s.grasp}/v1/samples/stats").json()["pending_candidates"] > 0, 120,
          "a plan waiting for its outcome")
    t0 = time.monotonic()
    s.clock_shift.write_text(str(30 * 24 * 3600))  # grasp's wall clock 30 days ahead, now
    job = _finished(s, job_id, 180)
    executed = sum(1 for c in job["cycles"] if c["outcome"] in LABELLED)
    # Pruning ran (every second) on the stepped clock: acknowledged samples older than the
    # 7-day retention go (they are in the trainer), nothing that waits for an outcome does.
    motion = _labelled_at_motion(s)
    trainer = _poll(lambda: (t := s.http.get(f"{s.trainer}/v1/gantries").json()["total_samples"]) >= motion and t,
                    90, "the trainer holding every label")
    assert trainer == motion, (trainer, motion)
    stats = s.http.get(f"{s.grasp}/v1/samples/stats").json()
    s.clock_shift.write_text("0")
    _record(Row("Wall clock stepped +30 days on grasp mid-job",
                f"job {job['status']}; pending candidates kept (pruned on the monotonic clock) and joined: "
                f"{executed} new labels reached the trainer; acknowledged samples past the retention pruned "
                f"({pruned_before['samples']} → {stats['samples']} rows at grasp, all already in the trainer)",
                time.monotonic() - t0, motion - trainer))
