"""The simulated MX-64(2.0) firmware: the Protocol 2.0 control table backed by taskforge's model.

:class:`Firmware` is the servo (control table + :class:`taskforge.devices.dxl.model.MX64Model`,
the DC-motor model of the built-in device) with a pure ``handle(packet, now) -> reply | None``
(no I/O, never sleeps); :class:`InstructionFramer` frames an instruction stream the way a servo
does. The pty server (:mod:`taskforge_dynamixel2.server`) serves them in real time; the in-process
simulator (:class:`taskforge_dynamixel2.device.DxlXSim`) calls :meth:`Firmware.read` and
:meth:`Firmware.write` directly, so both paths share the firmware's checks and quantization.

Behaviour (ROBOTIS e-Manual, MX-64(2.0) / XM430; **(check)** where the manual is silent):

* Modes. Only current control (Operating Mode 0) drives the model: with torque on, the model gets
  Goal Current (102), which must lie within +-Current Limit (38). In any other mode the model gets
  0 mA (velocity, position and PWM control are stored only, not simulated).
* Errors of a WRITE (nothing is changed): an address that is reserved, read-only or past the
  table -> access error (7); an EEPROM field while Torque Enable is 1 -> access error (7); a write
  that covers only part of a multi-byte field -> data length error (5); a value outside the
  field's range -> data range error (4); a goal beyond its limit register (Goal Current beyond
  Current Limit, Goal PWM beyond PWM Limit, Goal Velocity beyond Velocity Limit) -> data limit
  error (6). A READ past the end of the table is an access error; reserved bytes read 0.
* Hardware errors. Overheating (temperature above Temperature Limit (31), or ``force_overheat``)
  and input voltage (outside the voltage limits) set their bits in Hardware Error Status (70) and
  the alert bit (7) of every status packet. A condition whose bit is in Shutdown (63, default 52 =
  overheating, electrical shock, overload) turns torque off and latches it off until REBOOT:
  writing Torque Enable 1 then answers result fail (1) **(check)**.
* Bus Watchdog (98, 20 ms per unit). While it is 1..127 and no instruction reaches this servo
  for that long, the firmware sets it to 0xFF (-1): the goal is zeroed and the goal registers are
  read-only (access error) until 0 is written to it.
* Present Position counts turns in the modes that are not position control (multi-turn, as the
  e-Manual describes); it starts within 0..4095 at power-up and after REBOOT, and CLEAR
  (0x10 with ``01 44 58 4C 22``, only at rest) brings it back into that turn.
* Bad CRC. The server frames the stream itself (:class:`InstructionFramer`, which does not check
  the CRC): a frame with a bad CRC addressed to this servo is answered with CRC error (3), not
  executed. Broadcasts and other ids get no reply.
* Replies. Status Return Level (68): PING always; READ / SYNC_READ at >= 1; the others at 2. No
  reply to a broadcast except PING and this servo's part of SYNC_READ. Return Delay Time (9, 2 us
  per unit, default 250) is slept by the server before each reply (never here).
* SYNC_WRITE / SYNC_READ: only this servo's item is executed / answered. BULK_READ/WRITE are not
  implemented (an instruction error for a unicast, nothing for a broadcast). FACTORY_RESET is
  refused with torque on (access error) **(check)**; Baud Rate (8) is stored only.
* Time. The model is advanced to ``now`` in equal steps of at most ``MAX_STEP_S`` (5 ms) before
  every packet, and by the server on every wake-up; the goal current is held over each step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

from taskforge.devices.dxl.model import MX64Model, MX64Params
from taskforge.errors import ProtocolError

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2 import units

MAX_STEP_S = 0.005
INTERBYTE_TIMEOUT_S = 0.05
CLEAR_MULTI_TURN = bytes((0x01, 0x44, 0x58, 0x4C, 0x22))
_OWNER = ct.owner_map()
_GOALS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
_GOAL_LIMITS = {"goal_current": "current_limit", "goal_pwm": "pwm_limit",
                "goal_velocity": "velocity_limit"}


def mx64_2_model(position_rad: float = 0.0, ambient_c: float | None = None) -> MX64Model:
    """taskforge's MX-64 model with the 2.0 firmware's current ceiling (Current Limit 1941 x
    3.36 mA; the 12 V supply, 4.1 A at stall, binds well before it)."""
    params = dataclasses.replace(MX64Params(),
                                 current_limit_ma=ct.MX64_2.current_limit * ct.MX64_2.ma_per_unit)
    if ambient_c is not None:
        params = dataclasses.replace(params, ambient_c=float(ambient_c))
    return MX64Model(params, position_rad=position_rad)


class Firmware:
    """One simulated MX-64(2.0) (see the module docstring).

    ``on_goal_current(now, goal_ma)`` is called after every accepted write of Goal Current, and
    with 0 when the bus watchdog zeroes it.
    """

    def __init__(
        self,
        model: MX64Model | None = None,
        *,
        dxl_id: int = 1,
        force_overheat: bool = False,
        on_goal_current: Callable[[float, float], None] | None = None,
    ):
        self.model = model if model is not None else mx64_2_model()
        self.force_overheat = force_overheat
        self.on_goal_current = on_goal_current
        self.info = ct.MX64_2
        self.memory = bytearray(ct.TABLE_SIZE)
        self._t: float | None = None
        self._last_rx: float | None = None
        self._latched = False
        self._pending: tuple[int, bytes] | None = None
        self._turns = 0  # ticks added to the model's angle (multi-turn origin)
        self._factory_reset(0xFF)
        self.memory[ct.TABLE["id"].address] = dxl_id
        self._reboot()

    # -- state --------------------------------------------------------------------------------
    def field(self, name: str) -> int:
        """Stored value of a field (present values as of the last refresh)."""
        return ct.read_field(self.memory, name)

    def _set(self, name: str, value: int) -> None:
        entry = ct.TABLE[name]
        self.memory[entry.address : entry.address + entry.size] = ct.encode_field(name, value)

    @property
    def dxl_id(self) -> int:
        return self.memory[ct.TABLE["id"].address]

    @property
    def return_delay_s(self) -> float:
        return self.memory[ct.TABLE["return_delay_time"].address] * 2e-6

    @property
    def torque_on(self) -> bool:
        return bool(self.field("torque_enable"))

    @property
    def shutdown_latched(self) -> bool:
        """Torque is off because of a hardware-error shutdown (cleared by REBOOT)."""
        return self._latched

    @property
    def watchdog_expired(self) -> bool:
        return self.memory[ct.TABLE["bus_watchdog"].address] == ct.WATCHDOG_EXPIRED

    def hardware_errors(self) -> int:
        """The bits of Hardware Error Status (70) for the present conditions."""
        bits = 0
        m = self.model
        if self.force_overheat or m.temperature_c > self.field("temperature_limit"):
            bits |= ct.HW_OVERHEATING
        volts10 = m.voltage_v * 10.0
        if not self.field("min_voltage_limit") <= volts10 <= self.field("max_voltage_limit"):
            bits |= ct.HW_INPUT_VOLTAGE
        return bits

    def status_error(self, number: int = 0) -> int:
        """The ERR byte of a status packet: ``number`` plus the alert bit."""
        return number | (p2.ERR_ALERT if self.field("hardware_error_status") else 0)

    def goal_current_ma(self) -> float:
        """The current the model is driven with (0 outside current control or torque off)."""
        if not self.torque_on or self.field("operating_mode") != ct.MODE_CURRENT:
            return 0.0
        cap = self.field("current_limit")
        goal = max(-cap, min(cap, self.field("goal_current")))
        return goal * self.info.ma_per_unit

    def _update_safety(self) -> None:
        bits = self.hardware_errors()
        # A latched shutdown keeps its bits until REBOOT, as the firmware reports them.
        if self._latched:
            bits |= self.field("hardware_error_status")
        self._set("hardware_error_status", bits)
        if bits & self.field("shutdown"):
            self._latched = True
            self._set("torque_enable", 0)
        self.model.torque_enabled = self.torque_on and not self._latched

    def _refresh(self) -> None:
        m, info = self.model, self.info
        ticks = units.rad_to_ticks(m.position_rad) + self._turns + self.field("homing_offset")
        if self.field("operating_mode") == ct.MODE_POSITION:
            ticks %= units.TICKS_PER_REV
        velocity = units.rad_s_to_velocity(m.velocity_rad_s)
        self._set("present_position", ticks)
        self._set("present_velocity", velocity)
        current = units.ma_to_current(m.current_ma, info.ma_per_unit)
        self._set("present_current", current)
        self._set("present_input_voltage", min(0xFFFF, max(0, round(m.voltage_v * 10.0))))
        self._set("present_temperature", min(255, max(0, round(m.temperature_c))))
        self._set("moving", int(abs(velocity) > self.field("moving_threshold")))
        if self._t is not None:
            self._set("realtime_tick", round(self._t * 1000.0) % 32768)
        self._set("registered_instruction", int(self._pending is not None))

    # -- power-up, reboot, reset --------------------------------------------------------------
    def _factory_reset(self, mode: int) -> None:
        keep = {"id": self.field("id"), "baud_rate": self.field("baud_rate")}
        for name, entry in ct.TABLE.items():
            self._set(name, entry.default)
        if mode in (0x01, 0x02):
            self._set("id", keep["id"])
        if mode == 0x02:
            self._set("baud_rate", keep["baud_rate"])

    def _reboot(self) -> None:
        """RAM to its defaults, torque off, hardware errors re-detected, one turn of position."""
        for name, entry in ct.TABLE.items():
            if not entry.eeprom:
                self._set(name, entry.default)
        self._latched = False
        self._pending = None
        self._clear_turns()
        self._update_safety()
        self._refresh()

    def _reset_and_reboot(self, mode: int) -> None:
        self._factory_reset(mode)
        self._reboot()

    def _clear_turns(self) -> None:
        raw = units.rad_to_ticks(self.model.position_rad)
        self._turns = -units.TICKS_PER_REV * (raw // units.TICKS_PER_REV)

    # -- time ---------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Advance the model to ``now`` (the first call only sets the clock) in steps <= 5 ms,
        then apply the bus watchdog."""
        if self._t is None:
            self._t = now
            return
        dt = now - self._t
        if dt > 0.0:
            n = max(1, math.ceil(dt / MAX_STEP_S - 1e-9))
            h = dt / n
            goal = self.goal_current_ma()
            for _ in range(n):
                self.model.step(goal, h)
                self._update_safety()
            self._t = now
        self._check_watchdog(now)

    def _check_watchdog(self, now: float) -> None:
        units_20ms = self.field("bus_watchdog")
        if not 1 <= units_20ms <= 127 or self._last_rx is None:
            return
        if now - self._last_rx > units_20ms * ct.WATCHDOG_UNIT_S:
            self._set("bus_watchdog", ct.WATCHDOG_EXPIRED)
            for name in _GOALS:
                self._set(name, 0)
            if self.on_goal_current is not None:
                self.on_goal_current(now, 0.0)

    # -- memory access ------------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[bytes, int]:
        """``(data, error number)``: bytes ``address..address+length-1`` with fresh present
        values, or ``(b"", access error)`` past the end of the table."""
        if length < 1 or address + length > ct.TABLE_SIZE:
            return b"", p2.ERR_ACCESS
        self._refresh()
        return bytes(self.memory[address : address + length]), 0

    def write(self, address: int, data: bytes, now: float, *, apply: bool = True) -> int:
        """Write ``data`` at ``address``; return 0 or the error number (nothing changed)."""
        end = address + len(data)
        if not data or end > ct.TABLE_SIZE:
            return p2.ERR_ACCESS
        names = list(dict.fromkeys(_OWNER[address:end]))
        if None in names or not all(ct.TABLE[n].writable for n in names):
            return p2.ERR_ACCESS
        if self.watchdog_expired and any(n in _GOALS for n in names):
            return p2.ERR_DATA_RANGE  # the e-Manual (Bus Watchdog, 98): a Data Range Error
        if self.torque_on and any(ct.TABLE[n].eeprom for n in names):
            return p2.ERR_ACCESS  # EEPROM is locked while torque is on
        first, last = ct.TABLE[names[0]], ct.TABLE[names[-1]]
        if first.address != address or last.address + last.size != end:
            return p2.ERR_DATA_LENGTH
        scratch = bytearray(self.memory)
        scratch[address:end] = data
        for name in names:
            entry = ct.TABLE[name]
            if not entry.low <= ct.read_field(scratch, name) <= entry.high:
                return p2.ERR_DATA_RANGE
        if "operating_mode" in names and scratch[11] not in ct.OPERATING_MODES:
            return p2.ERR_DATA_RANGE
        for goal, limit in _GOAL_LIMITS.items():
            if goal in names and abs(ct.read_field(scratch, goal)) > ct.read_field(scratch, limit):
                return p2.ERR_DATA_LIMIT
        if "torque_enable" in names and self._latched and ct.read_field(scratch, "torque_enable"):
            return p2.ERR_RESULT_FAIL
        if apply:
            self._apply(scratch, names, now)
        return 0

    def _apply(self, scratch: bytearray, names: list[str], now: float) -> None:
        mode_before = self.field("operating_mode")
        self.memory[:] = scratch
        if "bus_watchdog" in names:
            self._last_rx = now  # the watchdog counts from when it is set
        if "operating_mode" in names and self.field("operating_mode") != mode_before:
            self._clear_turns()
        self._update_safety()
        if "goal_current" in names and self.on_goal_current is not None:
            self.on_goal_current(now, self.field("goal_current") * self.info.ma_per_unit)

    # -- packets ------------------------------------------------------------------------------
    def replies_to(self, instruction: int) -> bool:
        """Whether Status Return Level lets a unicast ``instruction`` be answered."""
        level = self.field("status_return_level")
        if instruction == p2.PING:
            return True
        if instruction in (p2.READ, p2.SYNC_READ):
            return level >= 1
        return level >= 2

    def handle_frame(self, frame: bytes, now: float) -> bytes | None:
        """Handle one complete raw frame (CRC not yet checked), as a servo does."""
        if p2.crc_ok(frame):
            try:
                packet = p2.decode_instruction(frame)
            except ProtocolError:
                return None
            return self.handle(packet, now)
        self.advance(now)
        if frame[4] != self.dxl_id or len(frame) <= p2.PREFIX or not self.replies_to(frame[7]):
            return None
        return p2.encode_status(self.dxl_id, self.status_error(p2.ERR_CRC))

    def handle(self, packet: p2.InstructionPacket, now: float) -> bytes | None:
        """Execute one instruction at time ``now``; return the status packet or None."""
        self.advance(now)
        own = self.dxl_id
        inst, params = packet.instruction, bytes(packet.params)
        if packet.id not in (own, p2.BROADCAST_ID):
            return None
        self._last_rx = now
        if inst == p2.SYNC_WRITE:
            self._sync_write(params, now)
            return None
        if inst == p2.SYNC_READ:
            return self._sync_read(params) if packet.id == p2.BROADCAST_ID else None
        data, error, after = b"", 0, None
        if inst == p2.PING:
            info = self.field("model_number").to_bytes(2, "little")
            data = info + bytes((self.field("firmware_version"),))
        elif inst == p2.READ:
            if len(params) != 4:
                error = p2.ERR_DATA_LENGTH
            else:
                address, length = int.from_bytes(params[:2], "little"), int.from_bytes(
                    params[2:], "little")
                data, error = self.read(address, length)
        elif inst in (p2.WRITE, p2.REG_WRITE):
            if len(params) < 3:
                error = p2.ERR_DATA_LENGTH
            else:
                address = int.from_bytes(params[:2], "little")
                error = self.write(address, params[2:], now, apply=inst == p2.WRITE)
                if inst == p2.REG_WRITE and not error:
                    self._pending = (address, params[2:])
        elif inst == p2.ACTION:
            if self._pending is None:
                error = p2.ERR_INSTRUCTION
            else:
                (address, pending), self._pending = self._pending, None
                error = self.write(address, pending, now)
        elif inst == p2.REBOOT:
            after = self._reboot
        elif inst == p2.FACTORY_RESET:
            if len(params) != 1 or params[0] not in (0xFF, 0x01, 0x02):
                error = p2.ERR_DATA_RANGE
            elif self.torque_on:
                error = p2.ERR_ACCESS
            else:
                after = functools.partial(self._reset_and_reboot, params[0])
        elif inst == p2.CLEAR:
            if params != CLEAR_MULTI_TURN:
                error = p2.ERR_DATA_RANGE
            elif self.model.velocity_rad_s != 0.0:
                error = p2.ERR_RESULT_FAIL
            else:
                self._clear_turns()
        else:
            error = p2.ERR_INSTRUCTION
        reply = None
        broadcast = packet.id == p2.BROADCAST_ID
        if (inst == p2.PING or not broadcast) and self.replies_to(inst):
            self._refresh()
            reply = p2.encode_status(own, self.status_error(error), data)
        if after is not None:  # REBOOT / FACTORY_RESET answer first, as the firmware does
            after()
        return reply

    def _sync_write(self, params: bytes, now: float) -> None:
        if len(params) < 5:
            return
        address, size = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
        if size < 1 or (len(params) - 4) % (size + 1):
            return
        for i in range(4, len(params), size + 1):
            if params[i] == self.dxl_id:
                self.write(address, params[i + 1 : i + 1 + size], now)
                return

    def _sync_read(self, params: bytes) -> bytes | None:
        if len(params) < 5 or self.dxl_id not in params[4:] or not self.replies_to(p2.SYNC_READ):
            return None
        address, size = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
        data, error = self.read(address, size)
        return p2.encode_status(self.dxl_id, self.status_error(error), data)


class InstructionFramer:
    """Split an instruction byte stream into complete frames, CRC NOT checked.

    Like :class:`~taskforge_dynamixel2.protocol.PacketReader` in its header search (an impossible
    id or LEN skips a byte), but a complete frame is returned whatever its CRC, so that the
    servo can answer it with a CRC error.
    """

    def __init__(self, max_length: int = p2.DEFAULT_MAX_LEN) -> None:
        self._buf = bytearray()
        self.max_length = max_length
        self.discarded_bytes = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        while True:
            start = buf.find(p2.HEADER)
            if start < 0:
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and p2.HEADER.startswith(bytes(buf[-k:])):
                        keep = k
                        break
                self._discard(len(buf) - keep)
                return frames
            self._discard(start)
            if len(buf) < p2.PREFIX:
                return frames
            length = buf[5] | buf[6] << 8
            if buf[4] in (0xFD, 0xFF) or not p2.MIN_INSTRUCTION_LEN <= length <= self.max_length:
                self._discard(1)
                continue
            end = p2.PREFIX + length
            if len(buf) < end:
                return frames
            frames.append(bytes(buf[:end]))
            del buf[:end]

    def expire(self) -> list[bytes]:
        """The line went quiet mid-frame: drop stale bytes, keeping any frame found behind them."""
        frames: list[bytes] = []
        while self._buf:
            self._discard(1)
            frames += self.feed(b"")
        return frames

    def _discard(self, n: int) -> None:
        if n > 0:
            del self._buf[:n]
            self.discarded_bytes += n
