"""`python -m bench.registry_bench`: the model registry's operations on its three stores.

Files (one machine), the database store on SQLite and on PostgreSQL (a fresh database on the
server `LEAFGRASP_TEST_POSTGRES_URL` names, dropped afterwards). Per store, `--rounds` times:
commit the shipped model (0.48 MB) as a new version, read its bytes back, write a second host's
local copy of it (`model_dir` on a registry with an empty folder: what a standby does the first
time it serves the leader's version), promote it, append a decision, and list the registry.
Writes bench/results/registry.json. Wall times, p50 and max, in ms.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from services.trainer.registry import ModelRegistry, Registry
from services.trainer.registry_db import DatabaseRegistry
from services.trainer.settings import DEFAULT_MODEL_DIR
from services.trainer.site_dataset import SiteDataset, sqlite_url

__all__ = ["main"]

RESULTS = Path(__file__).with_name("results") / "registry.json"


@contextmanager
def _stores(root: Path, which: list[str]) -> Iterator[dict[str, tuple[Registry, Callable[[Path], Registry]]]]:
    """Each store: a registry, and how to open another host's registry on the same store."""
    out: dict[str, tuple[Registry, Callable[[Path], Registry]]] = {}
    datasets: list[SiteDataset] = []

    def on(url: str) -> Callable[[Path], Registry]:
        def open_(folder: Path) -> Registry:
            ds = SiteDataset(url)
            datasets.append(ds)
            return DatabaseRegistry(ds.engine, folder)
        return open_

    pg_cm = None
    try:
        if "files" in which:
            out["files"] = (ModelRegistry(root / "files"), lambda folder: ModelRegistry(root / "files"))
        if "sqlite" in which:
            opener = on(sqlite_url(root / "site.db"))
            out["sqlite"] = (opener(root / "sqlite-a"), opener)
        if "postgresql" in which:
            pg_cm = _fresh_database()
            opener = on(pg_cm.__enter__())
            out["postgresql"] = (opener(root / "pg-a"), opener)
        yield out
    finally:
        for ds in datasets:
            ds.close()
        if pg_cm is not None:
            pg_cm.__exit__(None, None, None)


@contextmanager
def _fresh_database() -> Iterator[str]:
    """A new database on the server `LEAFGRASP_TEST_POSTGRES_URL` names; dropped on exit."""
    admin_url = os.environ.get("LEAFGRASP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
    name = f"leafgrasp_bench_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
        yield sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def _ms(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    value = fn()
    return (time.perf_counter() - t0) * 1000, value


def bench_store(reg: Registry, other_host: Callable[[Path], Registry], root: Path, rounds: int) -> dict[str, Any]:
    reg.seed(DEFAULT_MODEL_DIR)
    source = reg.model_dir(1)
    times: dict[str, list[float]] = {k: [] for k in
                                      ("commit", "model_bytes", "copy_on_other_host", "promote", "decision", "list")}
    for i in range(rounds):
        dt, version = _ms(lambda: reg.add(source))
        times["commit"].append(dt)
        times["model_bytes"].append(_ms(lambda v=version: reg.model_bytes(v))[0])
        standby = other_host(root / f"host-{i}")
        times["copy_on_other_host"].append(_ms(lambda v=version, s=standby: s.model_dir(v))[0])
        times["promote"].append(_ms(lambda v=version: reg.promote(v, reason="bench"))[0])
        times["decision"].append(_ms(lambda v=version: reg.record_decision("pass", v, bench=True))[0])
        times["list"].append(_ms(reg.list)[0])
    return {k: {"p50_ms": round(statistics.median(v), 2), "max_ms": round(max(v), 2), "n": len(v)}
            for k, v in times.items()} | {"versions": len(reg.versions())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--stores", default="files,sqlite,postgresql")
    args = parser.parse_args(argv)
    which = [s.strip() for s in args.stores.split(",") if s.strip()]
    result: dict[str, Any] = {"rounds": args.rounds, "model_bytes": (DEFAULT_MODEL_DIR / "model.onnx").stat().st_size,
                              "load_average_1m": round(os.getloadavg()[0], 2), "stores": {}}
    with tempfile.TemporaryDirectory(prefix="registry-bench-") as tmp, _stores(Path(tmp), which) as stores:
        for name, (reg, other) in stores.items():
            result["stores"][name] = bench_store(reg, other, Path(tmp) / f"{name}-hosts", args.rounds)
            print(name, json.dumps(result["stores"][name]))
    result["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
