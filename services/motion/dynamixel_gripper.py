"""Two-finger gripper on a Dynamixel XM430 in current-based position mode (Operating Mode 5).

In that mode the servo drives toward Goal Position but never pushes harder than Goal Current, so
closing on a leaf stalls the horn short of closed with Present Current at the limit: that is the
HELD evidence. Closing fully is EMPTY. A latched overload (Hardware Error Status bit 5) is
cleared by a reboot. With the bus watchdog enabled, a keep-alive thread talks to the servo often
enough that only a dead host lets it trip.
"""

from __future__ import annotations

import logging
import threading
import time

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.motion.dynamixel_bus import DynamixelBus
from services.motion.errors import DynamixelStatusError, GripperFault, GripperOverload
from services.motion.gripper import GripOutcome, Gripper, GripperReading, GripResult
from shared.errors import DeviceError, DeviceNotConnected, DeviceTimeout, UnsafeCommand
from shared.protocols import dynamixel as dxl

__all__ = ["XM430", "DynamixelGripperConfig", "DynamixelGripper"]

log = logging.getLogger(__name__)


class XM430:
    """Control-table addresses used here (XM430 e-manual)."""

    OPERATING_MODE = 11
    CURRENT_LIMIT = 38
    TORQUE_ENABLE = 64
    HARDWARE_ERROR_STATUS = 70
    BUS_WATCHDOG = 98
    GOAL_CURRENT = 102
    PROFILE_VELOCITY = 112
    GOAL_POSITION = 116
    MOVING = 122
    PRESENT_CURRENT = 126
    PRESENT_POSITION = 132
    MODE_CURRENT_BASED_POSITION = 5
    CURRENT_UNIT_MA = 2.69
    OVERLOAD_BIT = 0x20


class DynamixelGripperConfig(BaseModel):
    model_config = ConfigDict(frozen=True)

    port: str
    baudrate: int = 57600
    dxl_id: int = Field(default=1, ge=0, le=252)
    open_position_ticks: int = 2900
    closed_position_ticks: int = 1100
    goal_current_ma: float = Field(default=250.0, gt=0)
    closed_tolerance_ticks: int = Field(default=25, ge=1)
    held_current_fraction: float = Field(default=0.7, gt=0, le=1.0)
    move_timeout_s: float = Field(default=3.0, gt=0)
    reply_timeout_s: float = Field(default=0.05, gt=0)
    poll_interval_s: float = Field(default=0.005, ge=0)
    profile_velocity_raw: int = Field(
        default=0, ge=0, description="0.229 rpm units; 0 = the servo's velocity limit"
    )
    bus_watchdog_ms: int = Field(default=0, ge=0, le=2540, description="0 disables; a multiple of 20 ms")

    @model_validator(mode="after")
    def _check(self) -> DynamixelGripperConfig:
        if self.open_position_ticks == self.closed_position_ticks:
            raise ValueError("open and closed positions must differ")
        if self.bus_watchdog_ms % 20:
            raise ValueError("bus_watchdog_ms must be a multiple of 20")
        return self


class DynamixelGripper(Gripper):
    def __init__(self, config: DynamixelGripperConfig, *, bus: DynamixelBus | None = None) -> None:
        self.config = config
        self._bus = bus or DynamixelBus(config.port, config.baudrate, reply_timeout_s=config.reply_timeout_s)
        self._connected = False
        self._torque_latched_off = False
        self._abort = threading.Event()
        self._stop_keepalive = threading.Event()
        self._keepalive: threading.Thread | None = None
        self._closing_sign = 1 if config.closed_position_ticks > config.open_position_ticks else -1

    # ---- lifecycle -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._connected and self._bus.is_open

    def connect(self) -> None:
        """Open the port and configure the servo. A reconnect after a lost port keeps an
        e-stop's torque latch: torque stays off until `enable_torque` (the service's reset)."""
        if self.is_connected:
            return
        self._stop_keepalive_thread()
        self._bus.open()
        try:
            model, firmware = self._bus.ping(self.config.dxl_id)
            log.info(
                "gripper servo id %d: model %d firmware %d on %s",
                self.config.dxl_id,
                model,
                firmware,
                self.config.port,
            )
            self._configure(enable_torque=not self._torque_latched_off)
        except BaseException:
            self._bus.close()
            raise
        self._connected = True
        if self.config.bus_watchdog_ms:
            self._stop_keepalive.clear()
            self._keepalive = threading.Thread(
                target=self._keepalive_main, name="gripper-keepalive", daemon=True
            )
            self._keepalive.start()

    def close(self) -> None:
        self._stop_keepalive_thread()
        self._connected = False
        self._bus.close()

    def check_link(self) -> None:
        """PING the servo (the service's link watch between transactions): a pulled cable
        raises DeviceNotConnected and leaves the gripper disconnected; a servo that is merely
        slow to answer raises DeviceTimeout and stays connected."""
        self._require_connected()
        # One short try: the bus lock is held meanwhile and an e-stop's torque off waits for it.
        dxl_id = self.config.dxl_id
        self._bus.transact(dxl_id, dxl.ping_packet(dxl_id), retry=False, timeout_s=min(0.02, self.config.reply_timeout_s))

    def _stop_keepalive_thread(self) -> None:
        self._stop_keepalive.set()
        if self._keepalive is not None and self._keepalive is not threading.current_thread():
            self._keepalive.join(timeout=2.0)
        self._keepalive = None

    def _configure(self, *, enable_torque: bool = True) -> None:
        bus, dxl_id = self._bus, self.config.dxl_id
        error = bus.read(dxl_id, XM430.HARDWARE_ERROR_STATUS, 1).params[0]
        if error:
            log.warning("gripper servo reports hardware error 0x%02X; rebooting to clear it", error)
            bus.reboot(dxl_id)
            self._wait_ping()
        # EEPROM (operating mode) is writable only with torque off.
        bus.write_int(dxl_id, XM430.TORQUE_ENABLE, 0, 1)
        bus.write_int(dxl_id, XM430.BUS_WATCHDOG, 0, 1)  # also clears a watchdog error
        mode = bus.read(dxl_id, XM430.OPERATING_MODE, 1).params[0]
        if mode != XM430.MODE_CURRENT_BASED_POSITION:
            bus.write_int(dxl_id, XM430.OPERATING_MODE, XM430.MODE_CURRENT_BASED_POSITION, 1)
        bus.write_int(dxl_id, XM430.GOAL_CURRENT, self._goal_current_raw(), 2)
        bus.write_int(dxl_id, XM430.PROFILE_VELOCITY, self.config.profile_velocity_raw, 4)
        if not enable_torque:
            log.warning("gripper reconnected with its e-stop latch kept: torque stays off until reset")
            return
        bus.write_int(dxl_id, XM430.TORQUE_ENABLE, 1, 1)
        if self.config.bus_watchdog_ms:
            bus.write_int(dxl_id, XM430.BUS_WATCHDOG, self.config.bus_watchdog_ms // 20, 1)
        self._torque_latched_off = False

    def _wait_ping(self, timeout_s: float = 1.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._bus.ping(self.config.dxl_id)
                return
            except DeviceTimeout:
                if time.monotonic() > deadline:
                    raise

    def _goal_current_raw(self) -> int:
        return max(1, round(self.config.goal_current_ma / XM430.CURRENT_UNIT_MA))

    # ---- reading ---------------------------------------------------------------------------

    def read(self) -> GripperReading:
        self._require_connected()
        # One READ of 122..135 covers Moving, Present Current and Present Position.
        status = self._bus.read(self.config.dxl_id, XM430.MOVING, 14)
        params = status.params
        hardware_error = 0
        if status.alert:
            hardware_error = self._bus.read(self.config.dxl_id, XM430.HARDWARE_ERROR_STATUS, 1).params[0]
        current_raw = dxl.le_to_int(params[4:6], signed=True)
        position = dxl.le_to_int(params[10:14], signed=True)
        return GripperReading(
            position_ticks=position,
            current_ma=current_raw * XM430.CURRENT_UNIT_MA,
            moving=bool(params[0]),
            torque_on=not self._torque_latched_off,
            hardware_error=hardware_error,
        )

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnected("gripper not connected")

    def _require_ready(self) -> None:
        self._require_connected()
        if self._torque_latched_off:
            raise UnsafeCommand("gripper torque is off (e-stop); call enable_torque() first")

    def _raise_hardware(self, error: int) -> None:
        if error & XM430.OVERLOAD_BIT:
            raise GripperOverload("gripper servo overload latched; clear_fault() reboots it")
        raise GripperFault(f"gripper servo hardware error 0x{error:02X}")

    # ---- motion ----------------------------------------------------------------------------

    def _goal(self, position_ticks: int) -> None:
        try:
            status = self._bus.write_int(self.config.dxl_id, XM430.GOAL_POSITION, position_ticks, 4)
        except DynamixelStatusError as exc:
            if exc.error_number == dxl.StatusError.ACCESS:
                raise GripperFault(f"gripper refused a goal ({exc.message}); bus watchdog tripped?") from exc
            raise
        if status is not None and status.alert:
            self._raise_hardware(self._bus.read(self.config.dxl_id, XM430.HARDWARE_ERROR_STATUS, 1).params[0])

    def _settle(self, timeout_s: float) -> GripperReading:
        """Poll until the horn has stopped (two still readings in a row)."""
        deadline = time.monotonic() + timeout_s
        still = 0
        while True:
            if self._abort.is_set():
                raise GripperFault("gripper motion aborted (torque off)")
            reading = self.read()
            if reading.hardware_error:
                self._raise_hardware(reading.hardware_error)
            still = 0 if reading.moving else still + 1
            if still >= 2:
                return reading
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    f"gripper still moving after {timeout_s}s at {reading.position_ticks} ticks"
                )
            if self.config.poll_interval_s:
                self._abort.wait(self.config.poll_interval_s)

    def open_fingers(self, *, timeout_s: float | None = None) -> GripperReading:
        self._require_ready()
        self._abort.clear()
        self._goal(self.config.open_position_ticks)
        return self._settle(timeout_s or self.config.move_timeout_s)

    def close_fingers(self, *, timeout_s: float | None = None) -> GripResult:
        self._require_ready()
        self._abort.clear()
        started = time.monotonic()
        cfg = self.config
        self._bus.write_int(cfg.dxl_id, XM430.GOAL_CURRENT, self._goal_current_raw(), 2)
        self._goal(cfg.closed_position_ticks)
        reading = self._settle(timeout_s or cfg.move_timeout_s)
        shortfall = (cfg.closed_position_ticks - reading.position_ticks) * self._closing_sign
        goal_ma = self._goal_current_raw() * XM430.CURRENT_UNIT_MA
        if shortfall <= cfg.closed_tolerance_ticks:
            outcome = GripOutcome.EMPTY
        elif abs(reading.current_ma) >= cfg.held_current_fraction * goal_ma:
            outcome = GripOutcome.HELD
        else:
            raise GripperFault(
                f"fingers stopped {shortfall} ticks short of closed at {reading.current_ma:.0f} mA "
                f"(limit {goal_ma:.0f} mA): neither held nor empty"
            )
        result = GripResult(
            outcome=outcome,
            position_ticks=reading.position_ticks,
            current_ma=reading.current_ma,
            goal_current_ma=goal_ma,
            closed_position_ticks=cfg.closed_position_ticks,
            shortfall_ticks=max(0, shortfall),
            duration_s=time.monotonic() - started,
        )
        log.info(
            "gripper closed: %s at %d ticks, %.0f mA (%d ticks short)",
            outcome.value,
            result.position_ticks,
            result.current_ma,
            result.shortfall_ticks,
        )
        return result

    def torque_off(self) -> float:
        """E-stop path: stop any wait, write Torque Enable = 0, latch it."""
        started = time.perf_counter()
        self._torque_latched_off = True
        self._abort.set()
        try:
            # Short reply timeout: the e-stop cannot wait long for an answer it does not need.
            self._bus.write(self.config.dxl_id, XM430.TORQUE_ENABLE, b"\x00", timeout_s=0.02)
        except DeviceTimeout:
            log.warning("gripper torque-off sent but not confirmed")
        elapsed = time.perf_counter() - started
        log.warning("gripper torque off (%.1f ms)", elapsed * 1000)
        return elapsed

    def enable_torque(self) -> None:
        self._require_connected()
        self._bus.write_int(self.config.dxl_id, XM430.TORQUE_ENABLE, 1, 1)
        self._torque_latched_off = False
        self._abort.clear()

    def clear_fault(self) -> None:
        self._require_connected()
        log.warning("gripper: rebooting servo id %d to clear its fault", self.config.dxl_id)
        self._bus.reboot(self.config.dxl_id)
        self._wait_ping()
        self._configure()

    # ---- bus watchdog keep-alive -----------------------------------------------------------

    def _keepalive_main(self) -> None:
        period = self.config.bus_watchdog_ms / 1000.0 / 4
        while not self._stop_keepalive.wait(period):
            if time.monotonic() - self._bus.last_activity_s < period:
                continue
            try:
                self._bus.ping(self.config.dxl_id)
            except DeviceError as exc:
                log.warning("gripper keep-alive failed: %s", exc)
