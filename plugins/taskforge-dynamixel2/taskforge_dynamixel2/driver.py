"""The real Protocol 2.0 driver (MX-64(2.0), X-series) over a serial port, in current control.

Set-up (:meth:`DxlXDriver.open`): PING (model number check), Status Return Level 2 (RAM), torque
off, Bus Watchdog 0 (clears an expired watchdog), one READ of the EEPROM area 0..63; then, torque
being off, the EEPROM writes it needs (Return Delay Time 0, Operating Mode 0 = current control);
Goal Current 0, torque on, Bus Watchdog armed, and a read-back that torque is on in current mode.

One read-write cycle (:meth:`DxlXDriver.exchange`): one READ of the 21 bytes 126..146 (Present
Current, Velocity, Position, the two trajectory registers, Input Voltage, Temperature), then one
WRITE of Goal Current (102, 2 bytes), acknowledged. While a status packet carries the alert bit,
the cycle also reads Hardware Error Status (70). Bytes are built and parsed only by
:mod:`taskforge_dynamixel2.protocol`; this module moves them and keeps score.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

import serial
from taskforge.devices.base import Command, Driver
from taskforge.devices.usb_serial import AdapterChecked
from taskforge.errors import DeviceError

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2 import units

#: Attempts per start-up exchange before open() gives up.
SETUP_ATTEMPTS = 10
#: EEPROM bytes read at set-up (0..63: everything up to Shutdown)
EEPROM_LENGTH = 64
#: Keys of :attr:`DxlXDriver.stats`. All but ``watchdog_trips`` are among taskforge's standard
#: counters (``taskforge.runtime.shm.DRIVER_STAT_KEYS``); ``watchdog_trips`` is declared in
#: ``DxlX.stat_keys`` so that the wall-clock runtime mirrors it into telemetry too.
STAT_KEYS = (
    "ok",
    "timeouts",
    "checksum_errors",  # CRC-16 failures
    "protocol_errors",  # impossible LEN, bad stuffing, wrong packet kind or id byte
    "bad_replies",  # a valid packet that is not the expected answer, or an error status
    "discarded_bytes",
    "consecutive_failures",
    "watchdog_trips",
)
_PORT_ERRORS = (OSError, serial.SerialException)
_READER_MAX_LEN = 128  # the largest reply the driver asks for (64 bytes) with all its stuffing


class DxlXDriver(AdapterChecked, Driver):
    """:class:`~taskforge.devices.base.Driver` of one Protocol 2.0 servo in current control.

    ``exchange((current_ma,))`` returns ``(position_rad, velocity_rad_s, current_ma, voltage_v,
    temperature_c, error, hardware_error)`` or ``None`` after a recoverable failure (timeout, CRC
    error, malformed frame, wrong id or size, an error status), counted in :attr:`stats`.
    ``max_failures`` consecutive failures, or any error of the port itself, raise
    :class:`DeviceError` naming the port. After ``safe_after`` consecutive failed reads the
    driver writes zero current on every failing cycle (unacknowledged: the servo may still hear
    while it cannot be heard). Goal Current is saturated at the servo's Current Limit (38).

    ``timeout_s`` bounds the wait for one status packet. Nothing is opened before :meth:`open`,
    so an unopened driver pickles (the wall-clock runtime sends it to its device process).
    """

    def __init__(
        self,
        port: str,
        *,
        dxl_id: int,
        model: int = ct.MX64_2.number,
        baud: int = 1_000_000,
        timeout_s: float = 0.005,
        max_failures: int = 25,
        return_delay_zero: bool = True,
        bus_watchdog_ms: int = 100,
        safe_after: int = 3,
    ):
        if not 0 <= dxl_id <= p2.MAX_ID:
            raise ValueError(f"dxl_id must be 0..{p2.MAX_ID}, got {dxl_id}")
        if model not in ct.MODELS:
            raise ValueError(f"model must be one of {sorted(ct.MODELS)}, got {model}")
        if max_failures < 1:
            raise ValueError(f"max_failures must be >= 1, got {max_failures}")
        if not 0 <= bus_watchdog_ms <= 127 * 20:
            raise ValueError(f"bus_watchdog_ms must be 0..2540, got {bus_watchdog_ms}")
        self.port = port
        self.dxl_id = dxl_id
        self.model = ct.MODELS[model]
        self.baud = baud
        self.timeout_s = timeout_s
        self.max_failures = max_failures
        self.return_delay_zero = return_delay_zero
        self.watchdog_units = round(bus_watchdog_ms / 20)
        self.safe_after = safe_after
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self.current_limit = self.model.current_limit  # units; the servo's value after open()
        self.firmware_version: int | None = None
        self.hardware_error = 0
        self._serial: serial.Serial | None = None
        self._reader = p2.PacketReader("status", max_length=_READER_MAX_LEN)
        self._read_frame = p2.encode_read(dxl_id, ct.CYCLE_START, ct.CYCLE_LENGTH)
        self._unacked = False

    def __getstate__(self) -> dict[str, Any]:
        # A copy never shares the open port: it must open() its own.
        state = self.__dict__.copy()
        state["_serial"] = None
        state["_reader"] = p2.PacketReader("status", max_length=_READER_MAX_LEN)
        return state

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port and put the servo in current control at zero current (idempotent)."""
        if self._serial is not None:
            return
        self.check_adapter()  # an FTDI adapter (U2D2) at its 16 ms default
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=self.timeout_s,
                                         write_timeout=max(0.1, self.timeout_s))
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
        ping = self._setup_exchange(p2.encode_ping(self.dxl_id), 3, "PING")
        number = int.from_bytes(ping.params[:2], "little")
        self.firmware_version = ping.params[2]
        if number != self.model.number:
            known = ct.MODELS.get(number)
            name = f" ({known.name})" if known else ""
            raise DeviceError(self.port, f"id {self.dxl_id} is model {number}{name}, expected "
                              f"{self.model.number} ({self.model.name})")
        # Status Return Level is unknown until read: this WRITE may go unanswered (level 0/1).
        self._transact(self._write_frame("status_return_level", 2), 0)
        self._setup_write("torque_enable", 0)
        self._setup_write("bus_watchdog", 0)
        eeprom = self._setup_read(0, EEPROM_LENGTH)
        if self.return_delay_zero and ct.read_field(eeprom, "return_delay_time") != 0:
            self._setup_write("return_delay_time", 0)
        if ct.read_field(eeprom, "operating_mode") != ct.MODE_CURRENT:
            self._setup_write("operating_mode", ct.MODE_CURRENT)
        self.current_limit = ct.read_field(eeprom, "current_limit")
        self._setup_write("goal_current", 0)
        self._setup_write("torque_enable", 1)
        if self.watchdog_units:
            self._setup_write("bus_watchdog", self.watchdog_units)
        mode = ct.read_field(self._setup_read(11, 1), "operating_mode", 11)
        state = self._setup_read(64, 7)
        if mode != ct.MODE_CURRENT or ct.read_field(state, "torque_enable", 64) != 1:
            errors = ct.hardware_error_names(ct.read_field(state, "hardware_error_status", 64))
            why = f" (hardware error: {', '.join(errors)})" if errors else ""
            raise DeviceError(self.port, f"id {self.dxl_id} did not enter current control with "
                              f"torque on{why}")

    def close(self) -> None:
        """Zero Goal Current, torque off, Bus Watchdog off, close the port; never raises."""
        if self._serial is None:
            return
        self.send_safe()
        self._quiet(lambda: self._write_field("torque_enable", 0))
        self._quiet(lambda: self._write_field("bus_watchdog", 0))
        self._close_port()

    def send_safe(self) -> None:
        """WRITE Goal Current 0; never raises (failures are counted in :attr:`stats`)."""
        if self._serial is not None:
            self._quiet(lambda: self._write_field("goal_current", 0))

    # -- the read-write cycle -----------------------------------------------------------------
    def exchange(self, command: Command) -> tuple[float, ...] | None:
        """READ 126..146, then WRITE Goal Current for ``command[0]`` mA.

        The WRITE is skipped when the READ failed, so a failing cycle stays within one timeout.
        A missing or bad acknowledgement of the WRITE is counted but keeps the packet.
        """
        ser = self._require_open()
        try:
            if ser.in_waiting:  # a late reply to an earlier cycle must not pass for this one
                self._resync()
            status, cause = self._transact(self._read_frame, ct.CYCLE_LENGTH)
            if status is None:
                return self._fail(cause)
            self.rx_time = time.monotonic()
            self.stats["ok"] += 1
            self.stats["consecutive_failures"] = 0
            if status.alert:
                self._read_hardware_error()
            else:
                self.hardware_error = 0
            value = units.ma_to_current(float(command[0]), self.model.ma_per_unit,
                                        self.current_limit)
            ack = self._write_field("goal_current", value)
            if ack is not None and ack.error_number == p2.ERR_DATA_RANGE:
                self._rearm_watchdog()  # the servo's answer while its bus watchdog is expired
        except _PORT_ERRORS as exc:
            self._close_port(ser)
            raise DeviceError(self.port, f"serial port failed: {exc}") from exc
        return ct.cycle_fields(status.params, status.error, self.hardware_error,
                               self.model.ma_per_unit)

    def _read_hardware_error(self) -> None:
        reply, _ = self._transact(p2.encode_read(self.dxl_id, 70, 1), 1)
        if reply is not None:
            self.hardware_error = reply.params[0]

    def _rearm_watchdog(self) -> None:
        """Goal Current refused with a Data Range Error: the bus watchdog expired (this process
        stalled; the goal is always within the Current Limit, so no other range error can come
        from it). Clear and re-arm it; the next cycle's command goes through."""
        self.stats["watchdog_trips"] += 1
        self._write_field("bus_watchdog", 0)
        if self.watchdog_units:
            self._write_field("bus_watchdog", self.watchdog_units)

    def _fail(self, cause: str) -> None:
        self.stats["consecutive_failures"] += 1
        count = self.stats["consecutive_failures"]
        if count >= self.safe_after:
            # Blind: stop the motor until the servo is heard again; its acknowledgement, if
            # any, is skipped by the next READ.
            self._quiet(lambda: self._send(self._write_frame("goal_current", 0)))
            self._unacked = True
        if count >= self.max_failures:
            raise DeviceError(self.port, f"no valid status packet from id {self.dxl_id} for "
                              f"{count} consecutive reads (last: {cause})")
        return None

    # -- exchanges ----------------------------------------------------------------------------
    def _write_frame(self, name: str, value: int) -> bytes:
        entry = ct.TABLE[name]
        return p2.encode_write(self.dxl_id, entry.address, ct.encode_field(name, value))

    def _write_field(self, name: str, value: int) -> p2.StatusPacket | None:
        """WRITE one field and consume its acknowledgement; an error status is counted."""
        status, _ = self._transact(self._write_frame(name, value), 0)
        if status is not None and status.error_number:
            self.stats["bad_replies"] += 1
        return status

    def _setup_write(self, name: str, value: int) -> None:
        """A start-up WRITE, retried until acknowledged; DeviceError if the servo refuses it."""
        status = self._setup_exchange(self._write_frame(name, value), 0, f"WRITE {name}")
        if status.error_number:
            raise DeviceError(self.port, f"id {self.dxl_id} refused WRITE {name} = {value}: "
                              f"{p2.describe_error(status.error)}{self._hardware_why(status)}")

    def _hardware_why(self, status: p2.StatusPacket) -> str:
        """`` (hardware error: overheating)`` when ``status`` carries the alert bit."""
        if not status.alert:
            return ""
        reply, _ = self._transact(p2.encode_read(self.dxl_id, 70, 1), 1)
        names = ct.hardware_error_names(reply.params[0]) if reply is not None else []
        return f" (hardware error: {', '.join(names) or 'unknown'})"

    def _setup_read(self, address: int, length: int) -> bytes:
        frame = p2.encode_read(self.dxl_id, address, length)
        status = self._setup_exchange(frame, length, f"READ {address}+{length}")
        return status.params

    def _setup_exchange(self, frame: bytes, n_params: int, what: str) -> p2.StatusPacket:
        """One start-up exchange, retried on timeout or bad reply; DeviceError when all fail."""
        cause = "no attempt"
        for _ in range(SETUP_ATTEMPTS):
            status, cause = self._transact(frame, n_params, accept_errors=True)
            if status is None:
                continue
            if status.error_number == p2.ERR_CRC:  # our request was corrupted on the way
                cause = "the servo saw a CRC error"
                continue
            if status.error_number == 0 and len(status.params) != n_params:
                cause = f"{len(status.params)} parameter bytes, not {n_params}"
                continue
            return status
        raise DeviceError(self.port, f"id {self.dxl_id} did not answer {what} after "
                          f"{SETUP_ATTEMPTS} tries (last: {cause})")

    def _transact(self, frame: bytes, n_params: int, *, accept_errors: bool = False
                  ) -> tuple[p2.StatusPacket | None, str]:
        """Send ``frame`` and wait for our status with ``n_params`` parameters.

        Returns ``(status, "")`` or ``(None, cause)`` after counting the failure and resyncing.
        A READ answered with an error status is a failure; a WRITE's error status is returned
        (the caller decides), as is any status with ``accept_errors``.
        """
        self._send(frame)
        status, cause = self._receive(n_params)
        if status is not None and status.error_number and n_params and not accept_errors:
            self.stats["bad_replies"] += 1
            status, cause = None, f"error status ({p2.describe_error(status.error)})"
        if status is None:
            self._resync()
        return status, cause

    def _send(self, frame: bytes) -> None:
        self._require_open().write(frame)

    def _receive(self, n_params: int) -> tuple[p2.StatusPacket | None, str]:
        ser = self._require_open()
        reader = self._reader
        before = (reader.crc_errors, reader.errors, reader.discarded_bytes)
        try:
            packets = self._read_packets(ser, p2.PREFIX + p2.MIN_STATUS_LEN + n_params)
        finally:
            self.stats["checksum_errors"] += reader.crc_errors - before[0]
            self.stats["protocol_errors"] += ((reader.errors - before[1])
                                              - (reader.crc_errors - before[0]))
            self.stats["discarded_bytes"] += reader.discarded_bytes - before[2]
        if not packets:
            if reader.errors > before[1]:
                return None, "corrupted reply"
            self.stats["timeouts"] += 1
            return None, "timeout"
        if self._unacked and n_params and _is_ack(packets[0], self.dxl_id):
            # the late acknowledgement of a blind safe write: skip it, read on for ours
            self._unacked = False
            packets = packets[1:] or self._read_packets(
                ser, p2.PREFIX + p2.MIN_STATUS_LEN + n_params)
            if not packets:
                self.stats["timeouts"] += 1
                return None, "timeout"
        self._unacked = False
        status = packets[0]
        # an error status carries no data, whatever was asked
        size_ok = len(status.params) == n_params or (status.error_number and not status.params)
        if len(packets) > 1 or status.id != self.dxl_id or not size_ok:
            self.stats["bad_replies"] += 1
            return None, (f"unexpected reply (id {status.id}, {len(status.params)} parameter "
                          f"bytes, {len(packets)} packet(s))")
        return status, ""

    def _read_packets(self, ser: serial.Serial, frame_size: int) -> list:
        """Read until the reader yields a packet, the deadline passes or the reply is lost."""
        reader = self._reader
        errors_before = reader.errors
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
            # A refused frame and nothing else on the line: the one reply is lost, do not wait.
            if reader.errors > errors_before and not waiting and not reader.pending:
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


def _is_ack(status: p2.StatusPacket, dxl_id: int) -> bool:
    return status.id == dxl_id and not status.params
