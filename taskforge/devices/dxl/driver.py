"""The real MX-64 (Protocol 1.0 firmware) driver over a serial port, as the study ran it.

One read-write cycle is one READ of the 74-byte block at addresses 0..73, then one WRITE of Goal
Torque (addr 71). Bytes are built and parsed only by :mod:`taskforge.devices.dxl.protocol`;
this module only moves them and keeps score.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

import serial

from taskforge.devices.base import Command, Driver
from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.plausibility import BlockChecker
from taskforge.devices.usb_serial import AdapterChecked
from taskforge.errors import DeviceError

MODEL_MX64 = 310
#: Attempts per start-up exchange before open() gives up.
SETUP_ATTEMPTS = 10
#: Status error bits of the MX-64's Alarm Shutdown the driver stops on (when Shutdown (18) has
#: them, as its default 36 does): overheating and overload.
ALARM_BITS = p1.ERR_OVERHEATING | p1.ERR_OVERLOAD
#: Consecutive block reads carrying an alarm bit before the DeviceError: one is not enough, a
#: corrupted packet that still passes the 1-byte checksum may carry the bit; two are not luck.
ALARM_CONFIRM = 2
#: After a lost reply, how long the next reply is watched for bytes queued behind it (a stalled
#: line delivering its backlog at once: the first reply out is an old one).
LATE_GRACE_S = 0.001
STAT_KEYS = (
    "ok",
    "timeouts",
    "checksum_errors",
    "bad_replies",
    "implausible",
    "late_replies",
    "alarms",
    "discarded_bytes",
    "consecutive_failures",
)
_PORT_ERRORS = (OSError, serial.SerialException)
_ACK_SIZE = 4 + p1.MIN_LEN  # a status packet without parameters


class DxlDriver(AdapterChecked, Driver):
    """:class:`~taskforge.devices.base.Driver` of one MX-64 in torque (current) control mode.

    ``exchange((current_ma,))`` returns ``(position_rad, velocity_rad_s, current_ma, load,
    voltage_v, temperature_c, error)`` or ``None`` after a recoverable failure (timeout, checksum
    error, wrong id, short reply, a block that fails the plausibility checks of
    :mod:`~taskforge.devices.dxl.plausibility`), counted in :attr:`stats`. ``max_failures``
    consecutive failures, or any error of the port itself, raise :class:`DeviceError`.

    Late replies: after a lost reply (a timeout) the servo's answer may still come, late, and a
    stalled line delivers its backlog at once. A reply received while a late one is possible is
    refused (``late_replies``, the cycle fails) when more bytes are queued behind it within
    ``LATE_GRACE_S``; bytes waiting before a READ are dropped (``late_replies`` too).

    Alarms: a status packet whose error byte has a bit of :data:`ALARM_BITS` that the servo's
    Shutdown register (18) also has means its Alarm Shutdown turned the torque off. Each such
    block read is counted (``alarms``); :data:`ALARM_CONFIRM` in a row (at set-up or in the
    cycle) write goal torque 0 and raise :class:`DeviceError` naming the alarm.

    After ``safe_after`` consecutive failed reads the driver writes zero current on every
    failing cycle (the servo may still hear while it cannot be heard), until a read succeeds.

    ``timeout_s`` bounds the wait for one status packet; a reply interleaved with noise may take
    up to twice that. Nothing is opened before :meth:`open`, so an unopened driver pickles.
    """

    def __init__(
        self,
        port: str,
        *,
        dxl_id: int,
        baud: int = 1_000_000,
        timeout_s: float = 0.005,
        max_failures: int = 10,
        return_delay_zero: bool = True,
        safe_after: int = 3,
        check_constant_registers: bool = True,
    ):
        if not 0 <= dxl_id <= p1.MAX_ID:
            raise ValueError(f"dxl_id must be 0..{p1.MAX_ID}, got {dxl_id}")
        if max_failures < 1:
            raise ValueError(f"max_failures must be >= 1, got {max_failures}")
        self.port = port
        self.dxl_id = dxl_id
        self.baud = baud
        self.timeout_s = timeout_s
        self.max_failures = max_failures
        self.safe_after = safe_after
        self.check_constant_registers = check_constant_registers
        self.return_delay_zero = return_delay_zero
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self.status_return_level = 2
        self._serial: serial.Serial | None = None
        self._reader = p1.PacketReader("status")
        self._read_frame = p1.encode_read(dxl_id, ct.BLOCK_START, ct.BLOCK_LENGTH)
        self._checker: BlockChecker | None = None
        self._unacked = False
        self._late_possible = False  # a reply was lost: it may still come, late
        self._shutdown_bits = ALARM_BITS  # until the block is read: the factory Shutdown (36)
        self._alarm_reads = 0

    def __getstate__(self) -> dict[str, Any]:
        # A copy never shares the open port: it must open() its own.
        state = self.__dict__.copy()
        state["_serial"] = None
        state["_reader"] = p1.PacketReader("status")
        return state

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port and put the servo in torque control mode at zero torque (idempotent)."""
        if self._serial is not None:
            return
        self.check_adapter()  # an FTDI adapter at its 16 ms default
        try:
            self._serial = serial.Serial(
                self.port, self.baud, timeout=self.timeout_s, write_timeout=max(0.1, self.timeout_s)
            )
            self._serial.reset_input_buffer()
        except _PORT_ERRORS as exc:
            self._serial = None
            raise DeviceError(self.port, f"cannot open serial port: {exc}") from exc
        try:
            self._configure()
        except _PORT_ERRORS as exc:
            self._close_port()
            raise DeviceError(self.port, f"serial port failed during set-up: {exc}") from exc
        except BaseException:
            self._close_port()
            raise

    def _configure(self) -> None:
        """The study's start-up sequence, made safe first (each exchange retried a few times).

        Goal torque is zeroed before anything else, so a value left in the servo by another
        program never drives the motor when torque-control mode comes on; Moving Speed is
        zeroed so that wheel mode without torque control (after close) never spins the horn.
        """
        # The Status Return Level is unknown until the block is read, so this first WRITE may go
        # unacknowledged; the block read next shows whether it took effect.
        self._transact(self._write_frame("goal_torque", 0), 0)
        status = self._setup_exchange(self._read_frame, ct.BLOCK_LENGTH)
        block = status.params
        model = ct.read_field(block, "model_number")
        if model != MODEL_MX64:
            raise DeviceError(
                self.port, f"id {self.dxl_id} is model {model}, expected MX-64 ({MODEL_MX64})"
            )
        self._shutdown_bits = ct.read_field(block, "shutdown") & ALARM_BITS
        self._check_alarm(status.error)
        self.status_return_level = ct.read_field(block, "status_return_level")
        if ct.read_field(block, "moving_speed") != 0:
            self._setup_write("moving_speed", 0)
        if self.return_delay_zero and ct.read_field(block, "return_delay_time") != 0:
            self._setup_write("return_delay_time", 0)
        for limit in ("cw_angle_limit", "ccw_angle_limit"):
            if ct.read_field(block, limit) != 0:
                self._setup_write(limit, 0)
        self._setup_write("goal_torque", 0)
        if ct.read_field(block, "torque_control_mode_enable") != 1:
            self._setup_write("torque_control_mode_enable", 1)
        # The block as set up is the reference the plausibility checks compare against.
        status = self._setup_exchange(self._read_frame, ct.BLOCK_LENGTH)
        self._check_alarm(status.error)
        self._checker = BlockChecker(status.params, constant=self.check_constant_registers)

    def close(self) -> None:
        """Zero goal torque, leave torque-control mode, disable torque, close the port; never
        raises. The servo is left in wheel mode with zero Moving Speed and torque off (the EEPROM
        settings of the set-up, return delay 0 and wheel mode, are kept)."""
        if self._serial is None:
            return
        self.send_safe()
        self._quiet(lambda: self._write_field("torque_control_mode_enable", 0))
        self._quiet(lambda: self._write_field("torque_enable", 0))
        self._close_port()

    #: set by the device loop (:class:`~taskforge.runtime.device_loop.CommandGate`): every
    #: frame goes out through it, and once it is closed, those of ``exchange`` are the safe one
    gate: Any = None

    def send_safe_now(self) -> bool:
        """The safe WRITE at once from another thread while ``exchange`` runs: never on this
        half-duplex bus (it would collide with the READ reply). False: the exchange's next
        frame, which the closed gate turns into goal torque 0, is the safe command."""
        return False

    def send_safe(self) -> None:
        """WRITE goal torque 0; never raises (failures are counted in :attr:`stats`)."""
        if self._serial is not None:
            if self._checker is not None:
                self._checker.wrote_goal_torque(0)
            if self._late_possible or self._unacked:  # a reply may still be on the bus
                self._quiet(self._settle)
            self._quiet(lambda: self._write_field("goal_torque", 0))

    def _settle(self) -> None:
        """Let the half-duplex bus go quiet before a write that may follow a lost or
        unacknowledged reply (writing into a reply still being sent would garble both): drop
        input until none comes for ``LATE_GRACE_S``, for at most one status timeout."""
        ser = self._require_open()
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            if not ser.in_waiting:
                time.sleep(LATE_GRACE_S)
                if not ser.in_waiting:
                    break
            self._resync()
        self._unacked = self._late_possible = False

    # -- the read-write cycle -----------------------------------------------------------------
    def exchange(self, command: Command) -> tuple[float, ...] | None:
        """READ the block, then WRITE Goal Torque for ``command[0]`` mA.

        The WRITE is skipped when the READ failed, so a failing cycle stays within one timeout.
        A missing or bad acknowledgement of the WRITE is counted but does not discard the packet.
        """
        ser = self._require_open()
        try:
            waiting = ser.in_waiting
            if waiting:  # a late reply to an earlier cycle must not pass for this one
                # (up to one acknowledgement is expected after a blind safe write)
                if waiting > (_ACK_SIZE if self._unacked else 0):
                    self.stats["late_replies"] += 1
                self._resync()
            status, cause = self._transact(self._read_frame, ct.BLOCK_LENGTH)
            if status is None:
                return self._fail(cause)
            self._check_alarm(status.error)
            implausible = self._checker.check(status.params, time.monotonic(), status.error)
            if implausible is not None:
                self.stats["implausible"] += 1
                self._resync()
                return self._fail(implausible)
            self.rx_time = time.monotonic()
            self.stats["ok"] += 1
            self.stats["consecutive_failures"] = 0
            torque = units.ma_to_goal_torque(float(command[0]))
            self._checker.wrote_goal_torque(torque)
            self._write_field("goal_torque", torque)
        except _PORT_ERRORS as exc:
            self._close_port(ser)
            raise DeviceError(self.port, f"serial port failed: {exc}") from exc
        return _fields(status)

    def _check_alarm(self, error: int) -> None:
        """Count a block read whose error byte has a shutdown alarm; the ALARM_CONFIRM-th in a
        row writes goal torque 0 and raises DeviceError (see the class docstring)."""
        bits = error & self._shutdown_bits
        if not bits:
            self._alarm_reads = 0
            return
        self.stats["alarms"] += 1
        self._alarm_reads += 1
        if self._alarm_reads < ALARM_CONFIRM:
            return
        self.send_safe()
        names = " and ".join(p1.error_names(bits))
        raise DeviceError(
            self.port,
            f"id {self.dxl_id} reports {names} (status error byte {error:#04x}, "
            f"{self._alarm_reads} reads in a row): its alarm shutdown turned the torque off; "
            f"goal torque 0 written. Remove the cause (let it cool, free the load), then "
            f"re-enable torque or power-cycle the servo",
        )

    def _fail(self, cause: str) -> None:
        self.stats["consecutive_failures"] += 1
        count = self.stats["consecutive_failures"]
        if count >= self.safe_after:
            # Blind for safe_after cycles: stop the motor until the servo is heard again. No
            # wait for the acknowledgement (the servo is not being heard); the next cycle drops
            # it before its READ.
            self._checker.wrote_goal_torque(0)
            self._quiet(lambda: self._send(self._write_frame("goal_torque", 0)))
            self._unacked = True
        if count >= self.max_failures:
            raise DeviceError(
                self.port,
                f"no valid status packet from id {self.dxl_id} for {count} consecutive reads "
                f"(last: {cause})",
            )
        return None

    # -- exchanges ----------------------------------------------------------------------------
    def _write_frame(self, name: str, value: int) -> bytes:
        entry = ct.TABLE[name]
        return p1.encode_write(self.dxl_id, entry.address, ct.encode_field(name, value))

    def _write_field(self, name: str, value: int) -> p1.StatusPacket | None:
        """WRITE one control-table field; consume its status reply if the servo sends one."""
        frame = self._write_frame(name, value)
        if self.status_return_level < 2:
            self._send(frame)
            return None
        return self._transact(frame, 0)[0]

    def _setup_write(self, name: str, value: int) -> None:
        """A start-up WRITE, retried until acknowledged (if the servo acknowledges WRITEs)."""
        frame = self._write_frame(name, value)
        if self.status_return_level < 2:
            self._send(frame)
        else:
            self._setup_exchange(frame, 0)

    def _setup_exchange(self, frame: bytes, n_params: int) -> p1.StatusPacket:
        """One start-up exchange, retried on timeout or bad reply; DeviceError when all fail."""
        cause = "no attempt"
        for _ in range(SETUP_ATTEMPTS):
            status, cause = self._transact(frame, n_params)
            if status is not None:
                return status
        raise DeviceError(
            self.port,
            f"id {self.dxl_id} did not answer {frame.hex(' ')} after {SETUP_ATTEMPTS} tries "
            f"(last: {cause})",
        )

    def _transact(self, frame: bytes, n_params: int) -> tuple[p1.StatusPacket | None, str]:
        """Send ``frame`` and wait for our status with ``n_params`` parameters.

        Returns ``(status, "")`` or ``(None, cause)`` after counting the failure and resyncing.
        """
        self._send(frame)
        status, cause = self._receive(n_params)
        if status is None:
            self._resync()
        return status, cause

    def _send(self, frame: bytes) -> None:
        ser = self._require_open()
        if self.gate is None:
            ser.write(frame)
        else:
            self.gate.write(ser.write, frame, self._write_frame("goal_torque", 0))

    def _receive(self, n_params: int) -> tuple[p1.StatusPacket | None, str]:
        ser = self._require_open()
        reader = self._reader
        checksum_before, bad_before = reader.checksum_errors, reader.bad_error_bytes
        discarded_before = reader.discarded_bytes
        try:
            packets = self._read_packets(ser, 4 + p1.MIN_LEN + n_params, checksum_before)
        finally:
            self.stats["discarded_bytes"] += reader.discarded_bytes - discarded_before
        if not packets:
            if reader.checksum_errors > checksum_before or reader.bad_error_bytes > bad_before:
                self.stats["checksum_errors"] += 1  # a corrupt frame (bad sum or bit 7 set)
                return None, "checksum error"
            self.stats["timeouts"] += 1
            self._late_possible = True
            return None, "timeout"
        if self._unacked and n_params and _is_ack(packets[0], self.dxl_id):
            # the late acknowledgement of a blind safe write: skip it, read on for ours
            self._unacked = False
            packets = packets[1:] or self._read_packets(
                ser, 4 + p1.MIN_LEN + n_params, reader.checksum_errors)
            if not packets:
                self.stats["timeouts"] += 1
                self._late_possible = True
                return None, "timeout"
        self._unacked = False
        status = packets[0]
        if len(packets) > 1 or status.id != self.dxl_id or len(status.params) != n_params:
            self.stats["bad_replies"] += 1
            return None, (
                f"unexpected reply (id {status.id}, {len(status.params)} parameter bytes, "
                f"{len(packets)} packet(s))"
            )
        if self._late_possible:
            behind = self._bytes_behind(ser)
            if behind:
                self.stats["late_replies"] += 1
                return None, f"late reply ({behind} more bytes queued behind it: a backlog)"
            self._late_possible = False
        return status, ""

    def _bytes_behind(self, ser: serial.Serial) -> int:
        """Bytes received after a reply, waiting up to LATE_GRACE_S for the first of them."""
        behind = self._reader.pending + ser.in_waiting
        if not behind:
            time.sleep(LATE_GRACE_S)
            behind = self._reader.pending + ser.in_waiting
        return behind

    def _read_packets(self, ser: serial.Serial, frame_size: int, checksum_before: int) -> list:
        """Read until the reader yields a packet, the deadline passes or the reply is lost."""
        reader = self._reader
        deadline = time.monotonic() + self.timeout_s
        want = frame_size
        while True:
            chunk = ser.read(want)
            packets = reader.feed(chunk)
            if packets:
                return packets
            # A short read means pyserial's own timeout expired with the line quiet.
            if len(chunk) < want or time.monotonic() >= deadline:
                return []
            waiting = ser.in_waiting
            # A corrupted frame and nothing else on the line: the one reply is lost, do not wait.
            if reader.checksum_errors > checksum_before and not waiting and not reader.pending:
                return []
            want = max(1, waiting, frame_size - reader.pending)

    def _resync(self) -> None:
        """Drop buffered input so a late or partial reply cannot confuse the next exchange."""
        ser = self._require_open()
        dropped = self._reader.pending + ser.in_waiting
        ser.reset_input_buffer()
        self._reader.reset()
        self.stats["discarded_bytes"] += dropped

    # -- helpers ------------------------------------------------------------------------------
    def _require_open(self) -> serial.Serial:
        if self._serial is None:
            raise DeviceError(self.port, "driver is not open (call open() first)")
        return self._serial

    def _quiet(self, action: Callable[[], object]) -> None:
        """Run a best-effort exchange; count instead of raising."""
        try:
            action()
        except Exception:
            self.stats["bad_replies"] += 1

    def _close_port(self, ser: serial.Serial | None = None) -> None:
        ser = ser or self._serial
        self._serial = None
        self._reader.reset()
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()


def _is_ack(status: p1.StatusPacket, dxl_id: int) -> bool:
    return status.id == dxl_id and not status.params


def _fields(status: p1.StatusPacket) -> tuple[float, ...]:
    """Packet fields of the 74-byte block of a READ from address 0."""
    block = status.params
    return (
        units.ticks_to_rad(ct.read_field(block, "present_position")),
        units.speed_to_rad_s(ct.read_field(block, "present_speed")),
        units.current_to_ma(ct.read_field(block, "current")),
        units.load_to_fraction(ct.read_field(block, "present_load")),
        ct.read_field(block, "present_voltage") / 10.0,
        float(ct.read_field(block, "present_temperature")),
        float(status.error),
    )
