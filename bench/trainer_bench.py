"""Trainer service benchmark: pull throughput from two gantries, and new samples → release → served.

Everything runs as its own process on 127.0.0.1, as `leafgrasp up` would start it: a Zenoh router
(``python -m shared.router``), two real grasp services (``python -m services.grasp``, gantries g1
and g2) and the trainer (``python -m services.trainer``). The gantries' sample logs are filled
beforehand with labelled samples (teacher patches of scenes 1500+, labelled as if the outcome had
agreed with the teacher, so training is meaningful), then:

1. throughput: the trainer starts, discovers both gantries and pulls every sample (pages of
   ``--page`` through Zenoh, stored in SQLite, acknowledged); timed until all are stored;
2. latency: ``--new`` more labelled samples are written into the gantries' logs (that makes
   "enough new samples" for the trainer's retrain threshold); timed until the trainer's job
   starts, the release is published (seen by a subscriber here, signature verified), and both
   grasp services report serving the new version (their ModelStatus).

The gate data (frozen validation set, benchmark slice) and the teacher data set are built once
and cached under ``--work``/cache; their one-off build time is reported separately.

    python -m bench.trainer_bench                  # reduced recipe (minutes), writes bench/results/trainer.json
    python -m bench.trainer_bench --full           # the production recipe (150 teacher scenes, 200 epochs)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "trainer.json"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path


@dataclass
class Stack:
    work: Path
    children: list[Child] = field(default_factory=list)

    def spawn(self, name: str, args: list[str], env: dict[str, str]) -> Child:
        log_path = self.work / f"{name}.log"
        log = log_path.open("wb")
        proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env={**os.environ, **env, "PYTHONUNBUFFERED": "1"},
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        child = Child(name, proc, log_path)
        self.children.append(child)
        return child

    def stop(self) -> None:
        for child in reversed(self.children):
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        for child in reversed(self.children):
            try:
                child.proc.wait(15)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(5)


def wait_http(url: str, child: Child, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if child.proc.poll() is not None:
            raise RuntimeError(
                f"{child.name} exited: see {child.log_path}\n{child.log_path.read_text()[-3000:]}"
            )
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url, timeout=1).status_code == 200:
                return
        time.sleep(0.1)
    raise TimeoutError(f"{url} not ready within {timeout_s} s (log: {child.log_path})")


def wait_router(child: Child, timeout_s: float = 20) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if "router listening on" in child.log_path.read_text(errors="replace"):
            return
        if child.proc.poll() is not None:
            raise RuntimeError(f"router exited: {child.log_path.read_text()}")
        time.sleep(0.05)
    raise TimeoutError("router did not start")


# --------------------------------------------------------------------------------------------
# Data


def cached_dataset(path: Path, seeds: range) -> tuple[Any, float]:
    from services.trainer.dataset import PatchDataset
    from services.trainer.teacher import build_teacher_dataset

    if path.exists():
        return PatchDataset.load(path), 0.0
    t0 = time.perf_counter()
    ds = build_teacher_dataset(seeds)
    ds.save(path)
    return ds, time.perf_counter() - t0


def fill_sample_log(db: Path, gantry: str, pool: Any, n: int, offset: int) -> None:
    """`n` labelled samples (one tried candidate per plan) from patches of `pool`."""
    from services.grasp.sample_log import LoggedCandidate, SampleLog
    from shared.messages import GraspOutcome
    from shared.plan import GraspPlan

    log = SampleLog(db, gantry)
    try:
        for i in range(n):
            k = (offset + i) % len(pool)
            plan_id = uuid.uuid4().hex[:16]
            plan = GraspPlan(
                scene=f"{gantry}-{pool.scene_ids[k]}-{(offset + i) // len(pool)}",
                plan_id=plan_id,
                status="ok",
            )
            patch = pool.patches[k : k + 1]
            geometric = float(patch[0, -1, 16, 16])
            log.record_plan(plan, patch, [LoggedCandidate(0, geometric, None, 1.0)], 0)
            log.record_outcome(
                GraspOutcome(
                    outcome_id=uuid.uuid4().hex,
                    plan_id=plan_id,
                    cycle_id=f"c{offset + i}",
                    gantry_id=gantry,
                    outcome="held" if pool.labels[k] else "empty",
                    at=datetime.now(UTC),
                )
            )
    finally:
        log.close()


# --------------------------------------------------------------------------------------------
# Observing releases and model status


class Observer:
    """A Zenoh session here: release arrivals (verified) and each gantry's served version."""

    def __init__(self, endpoint: str, public_key: Path) -> None:
        from shared.zenoh_io.session import client_config, open_session

        self.session = open_session(client_config(endpoint, connect_timeout_ms=10_000))
        self.public_key = public_key
        self.releases: list[tuple[float, str]] = []
        self.served: dict[str, list[tuple[float, str | None]]] = {}
        self.errors: list[str] = []
        from services.trainer.puller import MODEL_STATUS_PATTERN
        from services.trainer.service import RELEASE_KEY

        self._subs = [
            self.session.declare_subscriber(RELEASE_KEY, self._on_release),
            self.session.declare_subscriber(MODEL_STATUS_PATTERN, self._on_status),
        ]

    def _on_release(self, sample: Any) -> None:
        from shared.messages import ModelRelease
        from shared.model_manifest import ModelManifest, sha256_bytes
        from shared.signing import verify_release
        from shared.wire import decode

        at = time.monotonic()
        try:
            release, arrays = decode(sample.payload.to_bytes(), ModelRelease)
            verify_release(self.public_key, release)
            manifest = ModelManifest.model_validate_json(release.manifest_json)
            if sha256_bytes(arrays["model"].tobytes()) != manifest.sha256:
                raise ValueError("sha256 mismatch")
            self.releases.append((at, release.version))
        except Exception as exc:  # recorded: the bench reports it
            self.errors.append(f"release: {exc}")

    def _on_status(self, sample: Any) -> None:
        from shared.messages import ModelStatus
        from shared.wire import decode

        status, _ = decode(sample.payload.to_bytes(), ModelStatus)
        self.served.setdefault(status.gantry_id, []).append((time.monotonic(), status.version))

    def released_at(self, version: str) -> float | None:
        return next((t for t, v in self.releases if v == version), None)

    def serving_since(self, gantry: str, version: str) -> float | None:
        return next((t for t, v in self.served.get(gantry, []) if v == version), None)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


# --------------------------------------------------------------------------------------------


def poll(check: Any, timeout_s: float, what: str, interval_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} within {timeout_s:.0f} s")
        time.sleep(interval_s)


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpus_available": len(os.sched_getaffinity(0)),
        "load_average_start": list(os.getloadavg()),
        "note": "shared machine: other jobs may run at the same time, so timings are noisy",
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from services.trainer.gate import GateData, SeedRange, recipe_tag
    from services.trainer.service import encode_release  # noqa: F401  (import check: trainer importable)
    from shared.signing import PUBLIC_KEY_PEM_FILENAME, generate_keypair

    work_root = Path(args.work)
    cache = work_root / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    run_dir = work_root / f"run-{datetime.now(UTC).strftime('%Y%m%dT%H%M%S')}"
    run_dir.mkdir(parents=True)
    recipe = {
        "teacher_scenes": 150 if args.full else args.teacher_scenes,
        "max_epochs": 200 if args.full else args.max_epochs,
        "patience": 15 if args.full else args.patience,
        "frozen_val_scenes": 40,
        "benchmark_scenes": 20,
        "threads": args.threads,
    }

    # --- one-off caches (gate data, teacher data, the pool of "outcome" patches)
    one_off: dict[str, float] = {}
    t0 = time.perf_counter()
    teacher_seeds = SeedRange(first=1000, count=recipe["teacher_scenes"])
    tag = recipe_tag()
    teacher_path = cache / f"teacher_{teacher_seeds.tag}_{tag}.npz"
    _, one_off["teacher_dataset_s"] = cached_dataset(teacher_path, teacher_seeds.seeds())
    pool, one_off["outcome_pool_s"] = cached_dataset(
        cache / f"outcome_pool_1500-1539_{tag}.npz", range(1500, 1540)
    )
    t_gate = time.perf_counter()
    had_gate = any((cache / "gate").glob(f"*_{tag}.npz"))
    GateData.load_or_build(cache / "gate", SeedRange(first=1900, count=40), SeedRange(first=1950, count=20))
    one_off["gate_data_s"] = 0.0 if had_gate else time.perf_counter() - t_gate
    one_off["total_s"] = time.perf_counter() - t0

    trainer_data = run_dir / "trainer"
    trainer_data.mkdir()
    shutil.copy(teacher_path, trainer_data / teacher_path.name)
    shutil.copytree(cache / "gate", trainer_data / "gate")
    keys = trainer_data / "keys"
    generate_keypair(keys)
    public_key = keys / PUBLIC_KEY_PEM_FILENAME

    gantries = ["g1", "g2"]
    per = args.per_gantry
    for i, g in enumerate(gantries):
        fill_sample_log(run_dir / g / "grasp" / "samples.sqlite3", g, pool, per, offset=i * per)

    stack = Stack(run_dir)
    result: dict[str, Any] = {
        "command": " ".join(["python -m bench.trainer_bench", *sys.argv[1:]]),
        "machine": machine(),
        "recipe": recipe,
        "one_off_cache_build_s": {k: round(v, 1) for k, v in one_off.items()},
    }
    observer: Observer | None = None
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        router = stack.spawn("router", ["-m", "shared.router", "--listen", endpoint], {})
        wait_router(router)
        observer = Observer(endpoint, public_key)
        common = {
            "LEAFGRASP_ZENOH_CONNECT": endpoint,
            "LEAFGRASP_THREADS": "1",
            "LEAFGRASP_LOG_LEVEL": "INFO",
        }
        grasp_urls = []
        for g in gantries:
            http_port = free_port()
            child = stack.spawn(
                f"grasp-{g}",
                ["-m", "services.grasp"],
                {
                    **common,
                    "LEAFGRASP_GANTRY_ID": g,
                    "LEAFGRASP_GRASP_HTTP_PORT": str(http_port),
                    "LEAFGRASP_GRASP_DATA_DIR": str(run_dir / g),
                    "LEAFGRASP_GRASP_PUBLIC_KEY": str(public_key),
                },
            )
            grasp_urls.append((f"http://127.0.0.1:{http_port}/healthz", child))
        for url, child in grasp_urls:
            wait_http(url, child, 60)

        threshold = 2 * per + args.new
        trainer_port = free_port()
        t_trainer = time.monotonic()
        trainer = stack.spawn(
            "trainer",
            ["-m", "services.trainer"],
            {
                **common,
                "LEAFGRASP_TRAINER_THREADS": str(args.threads),
                "LEAFGRASP_TRAINER_HTTP_PORT": str(trainer_port),
                "LEAFGRASP_TRAINER_DATA_DIR": str(trainer_data),
                "LEAFGRASP_TRAINER_RETRAIN_EVERY_N": str(threshold),
                "LEAFGRASP_TRAINER_PULL_PAGE_SIZE": str(args.page),
                "LEAFGRASP_TRAINER_PULL_INTERVAL_S": str(args.pull_interval),
                "LEAFGRASP_TRAINER_TEACHER_SCENES": str(recipe["teacher_scenes"]),
                "LEAFGRASP_TRAINER_TRAIN_MAX_EPOCHS": str(recipe["max_epochs"]),
                "LEAFGRASP_TRAINER_TRAIN_PATIENCE": str(recipe["patience"]),
            },
        )
        base = f"http://127.0.0.1:{trainer_port}"
        wait_http(base + "/healthz", trainer, 120)
        t_http = time.monotonic()
        http = httpx.Client(base_url=base, timeout=10)

        # --- 1. throughput
        first_seen: list[float] = []

        def all_pulled() -> bool:
            view = http.get("/v1/gantries").json()
            if view["total_samples"] and not first_seen:
                first_seen.append(time.monotonic())
            return view["total_samples"] >= 2 * per

        poll(all_pulled, 300, f"{2 * per} samples pulled", interval_s=0.02)
        t_all = time.monotonic()
        view = http.get("/v1/gantries").json()
        start = first_seen[0] if first_seen else t_http
        # The trainer's own clock: from discovering the first gantry to storing the last page.
        discovered = min(datetime.fromisoformat(g["discovered_at"]) for g in view["gantries"])
        last_pull = max(datetime.fromisoformat(g["last_pull_at"]) for g in view["gantries"])
        pull_wall_s = (last_pull - discovered).total_seconds()
        result["throughput"] = {
            "samples": 2 * per,
            "page_size": args.page,
            "wall_s_trainer_start_to_all_stored": round(t_all - t_trainer, 2),
            "wall_s_discovery_to_all_stored": round(pull_wall_s, 3),
            "samples_per_s_wall": round(2 * per / max(pull_wall_s, 1e-9), 1),
            "wall_s_first_seen_to_all_stored_polled": round(t_all - start, 3),
            "per_gantry": {
                g["gantry_id"]: {
                    "stored": g["samples_stored"],
                    "samples_per_s_while_pulling": round(g["samples_per_s"] or 0.0, 1),
                    "cursor": g["cursor"],
                    "acked_cursor": g["acked_cursor"],
                }
                for g in view["gantries"]
            },
            "note": "wall: trainer's discovered_at of the first gantry to its last_pull_at (both gantries "
            "pulled concurrently); per gantry: samples / time inside page queries + SQLite commits",
        }

        # --- 2. enough new samples -> job -> release -> served by both gantries
        jobs_before = {j["job_id"] for j in http.get("/v1/jobs").json()["jobs"]}
        half = args.new // 2
        for i, g in enumerate(gantries):
            fill_sample_log(
                run_dir / g / "grasp" / "samples.sqlite3",
                g,
                pool,
                args.new - half if i else half,
                offset=2 * per + i * half,
            )
        t_enough = time.monotonic()

        def new_job() -> dict[str, Any] | None:
            jobs = [j for j in http.get("/v1/jobs").json()["jobs"] if j["job_id"] not in jobs_before]
            return jobs[0] if jobs else None

        job = poll(new_job, 60, "a job triggered by the new samples", interval_s=0.02)
        t_job = time.monotonic()

        def finished() -> dict[str, Any] | None:
            record = http.get(f"/v1/jobs/{job['job_id']}").json()
            return record if record["state"] not in ("queued", "running") else None

        final = poll(finished, args.job_timeout, "the job finished", interval_s=0.2)
        t_done = time.monotonic()
        latency: dict[str, Any] = {
            "retrain_every_n": threshold,
            "new_samples_written": args.new,
            "pull_interval_s": args.pull_interval,
            "job_state": final["state"],
            "s_enough_samples_to_job_started": round(t_job - t_enough, 2),
            "s_enough_samples_to_job_finished": round(t_done - t_enough, 2),
            "job_phase_seconds": {k: round(v, 2) for k, v in final.get("phase_seconds", {}).items()},
            "train_report": {
                k: final["metrics"][k]
                for k in (
                    "epochs_run",
                    "best_epoch",
                    "val_accuracy",
                    "train_samples",
                    "val_samples",
                    "wall_time_s",
                )
            }
            if final.get("metrics")
            else None,
            "gate": None,
        }
        if final.get("gate"):
            gate = final["gate"]
            latency["gate"] = {
                "passed": gate["passed"],
                "reasons": gate["reasons"],
                "candidate_balanced_accuracy": gate["candidate"]["validation"]["balanced_accuracy"],
                "champion_balanced_accuracy": (gate["champion"] or {})
                .get("validation", {})
                .get("balanced_accuracy"),
                "candidate_good_share": gate["candidate"]["benchmark"]["good_share"],
                "champion_good_share": (gate["champion"] or {}).get("benchmark", {}).get("good_share"),
            }
        if final["state"] == "succeeded":
            version = final["candidate_model_version"]
            t_release = poll(lambda: observer.released_at(version), 30, f"release {version} seen")
            latency["s_enough_samples_to_release_published"] = round(t_release - t_enough, 2)
            served = {}
            for g in gantries:
                t_served = poll(lambda g=g: observer.serving_since(g, version), 60, f"{g} serving {version}")
                served[g] = round(t_served - t_enough, 2)
            latency["s_enough_samples_to_served"] = served
            latency["s_release_to_both_served"] = round(max(served.values()) - (t_release - t_enough), 2)
            latency["released_version"] = version
        result["latency"] = latency
        result["release_errors"] = observer.errors
        metrics = http.get("/metrics").text
        result["trainer_metrics"] = [line for line in metrics.splitlines() if line.startswith("leafgrasp_")]
        http.close()
    finally:
        if observer is not None:
            observer.close()
        stack.stop()
        result["machine"]["load_average_end"] = list(os.getloadavg())
        result["logs"] = str(run_dir)
    return result


def markdown(r: dict[str, Any]) -> str:
    t, lat = r.get("throughput", {}), r.get("latency", {})
    lines = [
        "## Trainer service",
        "",
        f"`{r['command']}` — recipe {r['recipe']}",
        "",
        "| measure | value |",
        "|---|---|",
        f"| samples pulled from 2 gantries | {t.get('samples')} (pages of {t.get('page_size')}) |",
        f"| pull throughput, discovery → last page stored | {t.get('samples_per_s_wall')} samples/s ({t.get('wall_s_discovery_to_all_stored')} s) |",
    ]
    for g, v in t.get("per_gantry", {}).items():
        lines.append(
            f"| {g}: throughput while pulling | {v['samples_per_s_while_pulling']} samples/s, acked {v['acked_cursor']} |"
        )
    lines += [
        f"| trainer process start → all stored | {t.get('wall_s_trainer_start_to_all_stored')} s |",
        f"| enough new samples → job started | {lat.get('s_enough_samples_to_job_started')} s (pull interval {lat.get('pull_interval_s')} s) |",
        f"| enough new samples → job {lat.get('job_state')} | {lat.get('s_enough_samples_to_job_finished')} s |",
        f"| enough new samples → release published | {lat.get('s_enough_samples_to_release_published', '—')} s |",
        f"| enough new samples → served by g1 / g2 | {lat.get('s_enough_samples_to_served', '—')} |",
        f"| job phases (s) | {lat.get('job_phase_seconds')} |",
        f"| gate | {lat.get('gate')} |",
        f"| one-off cache builds (s) | {r.get('one_off_cache_build_s')} |",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.trainer_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--per-gantry", type=int, default=1000, help="labelled samples in each gantry's log")
    p.add_argument("--new", type=int, default=64, help="new samples that make the retrain threshold")
    p.add_argument("--page", type=int, default=128, help="trainer pull page size")
    p.add_argument("--pull-interval", type=float, default=5.0, help="trainer poll interval when idle (s)")
    p.add_argument("--teacher-scenes", type=int, default=40)
    p.add_argument("--max-epochs", type=int, default=15)
    p.add_argument("--patience", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="trainer thread budget")
    p.add_argument("--full", action="store_true", help="the production recipe (slow: many minutes)")
    p.add_argument("--job-timeout", type=float, default=1800)
    p.add_argument("--work", default=str(REPO / "runs" / "trainer_bench"))
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    result = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(markdown(result))
    print(f"\nwritten {args.out}; logs in {result['logs']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
