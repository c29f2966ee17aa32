"""Async façades over the blocking device drivers, for the motion service and the job runner.

Serial waits run in worker threads (`asyncio.to_thread`) so the event loop never blocks.
The real-time stops (`stop`, `feed_hold`, `jog_cancel`, gripper `torque_off`) also go through a
thread: they take microseconds, but a write could still stall on a wedged port.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable, Mapping

from services.motion.estop import EstopReport, emergency_stop
from services.motion.gantry import CommandAck, GantryController, GantryStatus
from services.motion.gripper import Gripper, GripperReading, GripResult
from services.motion.needle import Needle, NeedleResult
from shared.machine.limits import MachinePose

__all__ = ["AsyncGantry", "AsyncGripper", "AsyncNeedle", "emergency_stop_async"]


class AsyncGantry:
    def __init__(self, gantry: GantryController) -> None:
        self.sync = gantry

    async def connect(self) -> None:
        await asyncio.to_thread(self.sync.connect)

    async def close(self) -> None:
        await asyncio.to_thread(self.sync.close)

    def status(self) -> GantryStatus:
        """Non-blocking: a snapshot of the state the reader thread keeps."""
        return self.sync.status()

    async def home(self, *, timeout_s: float | None = None, command_id: str | None = None) -> CommandAck:
        return await asyncio.to_thread(lambda: self.sync.home(timeout_s=timeout_s, command_id=command_id))

    async def move_to(
        self,
        target: MachinePose | Mapping[str, float],
        *,
        feed_mm_per_min: float | None = None,
        rapid: bool = False,
        wait: bool = True,
        timeout_s: float | None = None,
        command_id: str | None = None,
    ) -> CommandAck:
        return await asyncio.to_thread(
            lambda: self.sync.move_to(
                target,
                feed_mm_per_min=feed_mm_per_min,
                rapid=rapid,
                wait=wait,
                timeout_s=timeout_s,
                command_id=command_id,
            )
        )

    async def move_path(
        self,
        targets: Iterable[MachinePose | Mapping[str, float]],
        *,
        feed_mm_per_min: float,
        timeout_s: float | None = None,
    ) -> list[CommandAck]:
        moves = list(targets)
        return await asyncio.to_thread(
            lambda: self.sync.move_path(moves, feed_mm_per_min=feed_mm_per_min, timeout_s=timeout_s)
        )

    async def jog(self, target: Mapping[str, float], *, feed_mm_per_min: float) -> CommandAck:
        return await asyncio.to_thread(lambda: self.sync.jog(target, feed_mm_per_min=feed_mm_per_min))

    async def wait_idle(self, *, timeout_s: float | None = None) -> GantryStatus:
        return await asyncio.to_thread(lambda: self.sync.wait_idle(timeout_s=timeout_s))

    async def stop(self) -> None:
        await asyncio.to_thread(self.sync.stop)

    async def feed_hold(self) -> str:
        return await asyncio.to_thread(self.sync.feed_hold)

    async def resume(self) -> str:
        return await asyncio.to_thread(self.sync.resume)

    async def jog_cancel(self) -> str:
        return await asyncio.to_thread(self.sync.jog_cancel)

    async def soft_reset(self) -> None:
        await asyncio.to_thread(self.sync.soft_reset)


class AsyncGripper:
    def __init__(self, gripper: Gripper) -> None:
        self.sync = gripper

    async def connect(self) -> None:
        await asyncio.to_thread(self.sync.connect)

    async def close(self) -> None:
        await asyncio.to_thread(self.sync.close)

    async def open_fingers(self, *, timeout_s: float | None = None) -> GripperReading:
        return await asyncio.to_thread(lambda: self.sync.open_fingers(timeout_s=timeout_s))

    async def close_fingers(self, *, timeout_s: float | None = None) -> GripResult:
        return await asyncio.to_thread(lambda: self.sync.close_fingers(timeout_s=timeout_s))

    async def torque_off(self) -> float:
        return await asyncio.to_thread(self.sync.torque_off)

    async def read(self) -> GripperReading:
        return await asyncio.to_thread(self.sync.read)


class AsyncNeedle:
    def __init__(self, needle: Needle) -> None:
        self.sync = needle

    async def sample(
        self, depth_mm: float, dwell_s: float, *, timeout_s: float | None = None
    ) -> NeedleResult:
        return await asyncio.to_thread(lambda: self.sync.sample(depth_mm, dwell_s, timeout_s=timeout_s))

    async def retract(self, *, timeout_s: float | None = None) -> None:
        await asyncio.to_thread(lambda: self.sync.retract(timeout_s=timeout_s))


async def emergency_stop_async(gantry: GantryController | None, gripper: Gripper | None) -> EstopReport:
    return await asyncio.to_thread(emergency_stop, gantry, gripper)
