"""A pseudo-terminal that stands in for a USB serial port, with unplug / replug for tests, and
the thread skeleton of an emulator served on one.

The emulator owns the master side; drivers open `path` with pyserial. `path` is a symlink that
follows the current pty (as /dev/serial/by-id does for a real adapter), so a replugged device
comes back under the same name with a new pty behind it. `PtyEmulator` is what the grblHAL and
XM430 emulators share: the pty, the one thread that owns the device's state, start / stop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import select
import tempfile
import threading
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Self, TypeVar, cast

__all__ = ["PtyEmulator", "PtyLink", "ThreadCalls"]

T = TypeVar("T")

log = logging.getLogger(__name__)

_WRITE_GIVE_UP_S = 0.5


class PtyLink:
    """Master side of a pty plus a wake-up pipe, for one emulator thread to `wait` on."""

    def __init__(self, name: str, link_dir: str | None = None) -> None:
        self._own_dir = link_dir is None
        self._dir = link_dir or tempfile.mkdtemp(prefix=f"leafgrasp-{name}-")
        self.path = os.path.join(self._dir, name)
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._closed = False
        self.plug()

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def slave_name(self) -> str | None:
        with self._lock:
            return None if self._slave is None else os.ttyname(self._slave)

    def plug(self) -> None:
        """Create a fresh pty and point `path` at it."""
        with self._lock:
            if self._master is not None:
                return
            master, slave = os.openpty()
            # Raw mode on the slave: no echo of what we write, no CR/LF translation. The slave fd
            # stays open for the link's lifetime, otherwise reads on the master fail with EIO
            # whenever no client has the port open.
            tty.setraw(slave)
            os.set_blocking(master, False)
            tmp = self.path + ".tmp"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(os.ttyname(slave), tmp)
            os.replace(tmp, self.path)
            self._master, self._slave = master, slave
        self.wake()

    def unplug(self) -> None:
        """Close both sides: a client holding the port now gets I/O errors, as on a cable pull.
        `path` goes too, as /dev/serial/by-id does: left pointing at the closed pty's name, it
        would open whatever pty the kernel hands that number to next (another process's)."""
        with self._lock:
            master, slave = self._master, self._slave
            self._master = self._slave = None
            if master is not None:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
        for fd in (master, slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.wake()

    def wake(self) -> None:
        """Interrupt a `wait` in the emulator thread."""
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    def wait(self, timeout_s: float) -> bool:
        """Block up to `timeout_s` for input or a wake-up; True when input may be readable."""
        master = self._master
        fds = [self._wake_r] if master is None else [self._wake_r, master]
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return False
        if self._wake_r in ready:
            with contextlib.suppress(BlockingIOError, OSError):
                os.read(self._wake_r, 4096)
        return master is not None and master in ready

    def read(self) -> bytes:
        master = self._master
        if master is None:
            return b""
        try:
            return os.read(master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            # EIO while no client holds the slave open on some kernels: nothing to read.
            return b""

    def write(self, data: bytes) -> None:
        master = self._master
        if master is None or not data:
            return
        view = memoryview(data)
        deadline = time.monotonic() + _WRITE_GIVE_UP_S
        while view:
            try:
                n = os.write(master, view)
            except BlockingIOError:
                # The client is not reading: wait a little for room, then drop what is left (a
                # UART with nobody listening loses its output too).
                if time.monotonic() > deadline:
                    log.debug("pty %s: client not reading, dropped %d bytes", self.path, len(view))
                    return
                select.select([], [master], [], 0.05)
                continue
            except OSError as exc:
                log.debug("pty write failed on %s: %s", self.path, exc)
                return
            view = view[n:]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.unplug()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._own_dir:
            with contextlib.suppress(OSError):
                os.rmdir(self._dir)


class ThreadCalls:
    """Functions other threads run on an emulator's own thread, so its state has a single owner."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._queue: queue.SimpleQueue[tuple[Callable[[], Any], threading.Event, list[Any]]] = queue.SimpleQueue()

    def call(self, fn: Callable[[], T], *, on_thread: bool, wake: Callable[[], None]) -> T:
        """Run `fn` on the emulator thread (directly when it is not running) and return its result."""
        if not on_thread:
            return fn()
        done = threading.Event()
        box: list[Any] = []
        self._queue.put((fn, done, box))
        wake()
        if not done.wait(5.0):
            raise TimeoutError(f"{self._name} emulator thread did not answer")
        result = box[0]
        if isinstance(result, BaseException):
            raise result
        return cast(T, result)

    def drain(self) -> None:
        """Run every queued call (on the emulator thread, once per loop turn)."""
        while True:
            try:
                fn, done, box = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                box.append(fn())
            except BaseException as exc:  # handed back to the caller, who re-raises it
                box.append(exc)
            done.set()


class PtyEmulator(ABC):
    """A serial device on its own pty and thread: `start()`, open `port` with any client, `stop()`.

    All of the device's state belongs to that thread, so a subclass is one plain state machine:
    each loop pass waits up to `_wait_s` for input or a wake-up, runs the calls other threads
    queued through `_call`, then `_turn` (advance time, read ``self._link``, answer).
    """

    def __init__(self, name: str, *, calls_name: str) -> None:
        self._name = name
        self._link = PtyLink(name)
        self._calls = ThreadCalls(calls_name)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def plugged(self) -> bool:
        """False between `unplug` and `replug` (emulators that offer them)."""
        return self._link.plugged

    @property
    def port(self) -> str:
        """The serial port path to open (a symlink that survives unplug / replug)."""
        return self._link.path

    def start(self) -> Self:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"{self._name}-emulator", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._link.wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._link.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _call(self, fn: Callable[[], T]) -> T:
        """Run `fn` on the emulator thread (directly while it is not running)."""
        alive = self._thread is not None and self._thread.is_alive()
        return self._calls.call(fn, on_thread=alive, wake=self._link.wake)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._link.wait(self._wait_s(time.monotonic()))
            self._calls.drain()
            self._turn()

    @abstractmethod
    def _wait_s(self, now: float) -> float:
        """How long the loop may sleep at monotonic time `now` when no input arrives (s)."""

    @abstractmethod
    def _turn(self) -> None:
        """One pass of the device on its own thread, after the queued calls ran."""
