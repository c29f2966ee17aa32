"""The sim camera's read-ahead: render the views a job is about to capture before it asks.

A plant's first view costs a full render (about 1 s of CPU at 1440×1080); a repeat of a pose costs
nothing (`WorldRenderCache`). A job's captures are predictable from what the gantry is told, so
the pair is rendered in a low-priority worker process while the gantry is still on its way:

- **after each view**, the bed's next plant from the same height and wrist pose (a job visiting
  the bed in order);
- **on each move the controller accepts** whose end puts the camera where views are taken from,
  relative to another plant than the one imaged last (straight above its soil centre at
  `imaging_height_m`, a job's imaging pose, or where a view was captured relative to its plant),
  that pose: the move's G-code target, exactly where the emulator will stop. A job streams its
  paths as many short segments, so only a segment ending at such a station counts: a render of a
  pose passed on the way would take the worker's one slot and the cache's last pair for nothing;
- **at the twin's start, after a bed reset and on homing**, the bed's first plant from
  `imaging_height_m` (a job starts with it, by homing; under load the worker's start and one render
  take longer than homing and the first travel, so waiting for the homing was too late).

One render at a time: a prediction made while another is being rendered is dropped (the capture
then renders it itself, as without a read-ahead). A view of a plant being read ahead waits for
that render rather than doing it twice.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

from services.sim.greenhouse import CameraView, Greenhouse, SimPlant, machine_pose_from_axes
from services.sim.render import load_pair, render_seeded
from shared.machine.kinematics import imaging_pose
from shared.machine.limits import MachinePose
from shared.protocols.grbl import format_number
from shared.threads import apply_thread_budget

__all__ = ["ReadAhead"]

log = logging.getLogger(__name__)

_WAIT_S = 120.0  # a stuck worker must not hold a view for ever (its caller's wait ends first)
_PARENT_CHECK_S = 0.5
_STATION_MATCH_M = 0.0005  # a move ending within this of a station (and at its wrist angles) is an imaging move
_STATION_MATCH_DEG = 0.01
_STATIONS_KEPT = 8

# Where views are taken from, relative to a plant: the camera's offset from its soil centre (m) and
# the wrist's angles (A, B, C, degrees).
_Station = tuple[float, float, float, float, float, float]

_Files = dict[str, str]


@dataclasses.dataclass
class _Pending:
    plant_id: str
    future: Future[_Files]
    finish: Callable[[Future[_Files]], None]


class ReadAhead:
    """`after_view` from the capture path, `gantry_heading` from the gantry emulator's thread
    (it only hands the target over), `wait_for` before a capture, `close` at the end."""

    def __init__(self, greenhouse: Greenhouse, *, imaging_height_m: float | None) -> None:
        self.greenhouse = greenhouse
        self.imaging_height_m = imaging_height_m
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._pending: _Pending | None = None
        self._last_plant_id: str | None = None  # the plant of the last view captured
        self._stations: list[_Station] = [] if imaging_height_m is None else [(0.0, 0.0, imaging_height_m, 0.0, 0.0, 0.0)]
        self._heading: tuple[dict[str, float], bool] | None = None
        self._heading_ready = threading.Condition(self._lock)
        self._heading_thread: threading.Thread | None = None
        self._closed = False

    # ---- predictions -----------------------------------------------------------------------

    def after_view(self, view: CameraView) -> None:
        """The bed's next plant, from where this view was taken (offset by the bed's spacing)."""
        station = _station(view.camera_pose_g, view.plant, view.machine)
        with self._lock:
            self._last_plant_id = view.plant.plant_id
            if not any(_same_station(station, s) for s in self._stations):
                self._stations = [*self._stations, station][-_STATIONS_KEPT:]
        nxt = self.greenhouse.next_plant(view.plant)
        if nxt is not None:
            self._start(nxt, self.greenhouse.pose_over(view.machine, view.plant, nxt), "next in the bed")

    def gantry_heading(self, target: Mapping[str, float], *, homing: bool) -> None:
        """The controller accepted a move to `target` (or homing): judged on a thread of its own,
        since this runs on the emulator's thread and must not hold it."""
        with self._lock:
            if self._closed:
                return
            self._heading = (dict(target), homing)
            if self._heading_thread is None:
                self._heading_thread = threading.Thread(target=self._follow_headings, name="sim read-ahead headings",
                                                        daemon=True)
                self._heading_thread.start()
            self._heading_ready.notify()

    def _follow_headings(self) -> None:
        while True:
            with self._lock:
                while self._heading is None and not self._closed:
                    self._heading_ready.wait()
                if self._closed:
                    return
                assert self._heading is not None
                (target, homing), self._heading = self._heading, None
            try:
                self._predict_from_heading(target, homing)
            except Exception:  # an optimisation: the capture renders anyway
                log.exception("sim read-ahead: could not judge the gantry's target %s", target)

    def first_in_bed(self, why: str) -> None:
        """The bed's first plant, from the imaging height."""
        gh = self.greenhouse
        plants = gh.plants()
        if self.imaging_height_m is None or not plants:
            return
        order = {p.plant_id: i for i, p in enumerate(gh.config.bed.plants)}
        first = min(plants, key=lambda p: order.get(p.plant_id, len(order)))
        pose = imaging_pose(gh.motion_calibration, first.x_m, first.y_m, first.z_m, self.imaging_height_m)
        # as the controller will hold it: each axis to the 3 decimals motion sends
        pose = MachinePose(*(float(format_number(v)) for v in (pose.x_mm, pose.y_mm, pose.z_mm)))
        self._start(first, pose, f"first in the bed, {why}")

    def _predict_from_heading(self, target: dict[str, float], homing: bool) -> None:
        if homing:
            self.first_in_bed("on homing")
            return
        seen = self.imaging_view(target)
        if seen is not None:
            self._start(seen[0], seen[1], "the gantry's target")

    def imaging_view(self, target: Mapping[str, float]) -> tuple[SimPlant, MachinePose] | None:
        """The plant and pose a move to `target` will image, if it is an imaging move: the camera at
        a station of another plant than the one imaged last (a move over that one is the grasp's
        approach or retreat)."""
        gh = self.greenhouse
        pose = machine_pose_from_axes(target)
        cam_g = gh.camera_pose_g(pose)
        plant = gh.plant_in_view(cam_g)
        station = _station(cam_g, plant, pose)
        with self._lock:
            stations = list(self._stations)
            last = self._last_plant_id
        if plant.plant_id != last and any(_same_station(station, s) for s in stations):
            return plant, pose
        return None

    # ---- the worker ------------------------------------------------------------------------

    def _start(self, plant: SimPlant, pose: MachinePose, why: str) -> None:
        gh = self.greenhouse
        cam_g = gh.camera_pose_g(pose)
        if gh.plant_in_view(cam_g).plant_id != plant.plant_id:
            return
        camera = gh.extrinsics(cam_g, plant)
        calib = gh.calibration
        cache = gh.render_cache(plant)
        if cache.has_pose(calib, camera):
            return  # read ahead already (or captured: a retry's view)
        with self._lock:
            if self._closed or self._pending is not None:
                return
            if self._pool is None:
                self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_worker_init, initargs=(os.getpid(),))
            started = time.perf_counter()
            out_dir = tempfile.mkdtemp(prefix="leafgrasp-read-ahead-",
                                       dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
            future = self._pool.submit(render_seeded, plant.seed, plant.world.difficulty, calib,
                                       camera.rotation, camera.centre_m, out_dir)
            stored = threading.Lock()

            def finish(f: Future[_Files]) -> None:
                """Store the pair once (from the pool's callback or from a view that waited for it)."""
                if not stored.acquire(blocking=False):
                    return
                with self._lock:
                    if self._pending is not None and self._pending.future is f:
                        self._pending = None
                try:
                    if f.cancelled() or self._closed:  # closing ends the worker mid-render
                        return
                    exc = f.exception()
                    if exc is not None:  # an optimisation: the real view renders anyway
                        log.warning("sim read-ahead of %s failed: %r", plant.plant_id, exc)
                        return
                    cache.offer(calib, camera, load_pair(f.result()))
                finally:
                    shutil.rmtree(out_dir, ignore_errors=True)
                log.info("sim read-ahead (%s): %s ready in %.2f s", why, plant.plant_id, time.perf_counter() - started)

            self._pending = _Pending(plant.plant_id, future, finish)
        future.add_done_callback(finish)

    @property
    def busy(self) -> bool:
        """Whether a render is under way in the worker."""
        with self._lock:
            return self._pending is not None

    def wait_for(self, plant_id: str) -> None:
        """A view of the plant being read ahead waits for that render rather than doing it twice."""
        with self._lock:
            pending = self._pending
        if pending is not None and pending.plant_id == plant_id:
            with contextlib.suppress(Exception):  # failed, cancelled or stuck: the view renders itself
                pending.future.result(timeout=_WAIT_S)
            if pending.future.done():
                pending.finish(pending.future)

    def close(self) -> None:
        """Stop predicting; end the worker (a render under way is abandoned)."""
        with self._lock:
            self._closed = True
            self._heading_ready.notify_all()
            pool, self._pool = self._pool, None
        if pool is None:
            return
        # The worker is ended rather than waited for (up to a render's time); once it is gone the
        # pool's own shutdown returns at once and releases its locks (shutdown without waiting
        # left them to the resource tracker, which warned of leaked semaphores at exit).
        for process in list(getattr(pool, "_processes", {}).values()):
            with contextlib.suppress(Exception):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


def _station(camera_pose_g: np.ndarray, plant: SimPlant, machine: MachinePose) -> _Station:
    x, y, z = (float(v) for v in camera_pose_g[:3, 3])
    return (x - plant.x_m, y - plant.y_m, z - plant.z_m, machine.a_deg, machine.b_deg, machine.c_deg)


def _same_station(a: _Station, b: _Station) -> bool:
    return all(abs(u - v) <= _STATION_MATCH_M for u, v in zip(a[:3], b[:3], strict=True)) and all(
        abs(u - v) <= _STATION_MATCH_DEG for u, v in zip(a[3:], b[3:], strict=True))


def _worker_init(sim_pid: int) -> None:
    """The read-ahead process: below the cycle's own processes, one thread (the sim's budget), and
    gone within `_PARENT_CHECK_S` of the sim (`sim_pid`: given, not read here, since a sim that
    ended while this process was still importing is no longer its parent by now)."""
    with contextlib.suppress(OSError):
        os.nice(10)
    apply_thread_budget(1)
    threading.Thread(target=_exit_with_parent, args=(sim_pid,), name="read-ahead parent watch",
                     daemon=True).start()


def _exit_with_parent(parent_pid: int) -> None:
    # A pool worker holds both ends of its own task queue, so it never sees the sim go: a sim that
    # ends before its pool's manager thread has told the worker (SIGKILL, or uvicorn re-raising
    # SIGTERM at exit) left it waiting for ever, an orphan holding ~200 MB and the sim's stdout
    # (a supervisor's log pipe, which then never reached end of file).
    while os.getppid() == parent_pid:
        time.sleep(_PARENT_CHECK_S)
    os._exit(0)
