"""The simulated MX-64 firmware: the Protocol 1.0 control table backed by the physics model.

:class:`ControlTable` is the servo (control table + :class:`~taskforge.devices.dxl.model.MX64Model`)
with a pure ``handle(packet, now) -> reply bytes | None`` (no I/O, never sleeps);
:class:`InstructionFramer` frames an instruction stream the way a servo does. The pty server
(:mod:`taskforge.devices.dxl.server`) serves them in real time.

Behaviour choices (where the manual leaves room or the simulator simplifies):

* Torque. Effective torque = Torque Enable (24) and no overheating shutdown. Writing Torque Control
  Mode Enable (70) <- 1 also sets Torque Enable to 1. The model is driven by Goal Torque (71) only
  while addr 70 is 1 (clamped to Torque Limit and Max Torque); with addr 70 = 0 it gets 0 mA:
  position and wheel control are not simulated (Goal Position / Moving Speed are stored only).
* Range errors. A WRITE (or REG_WRITE) that touches a read-only or reserved address, goes past
  addr 73, gives a field a value outside its range, a Goal Torque magnitude above Torque Limit or
  Max Torque, or an EEPROM field while Lock (47) is 1, sets ERR_RANGE and changes nothing. Partial
  writes of a 2-byte field are checked on the resulting value. A READ past addr 73 reads zeros.
  Malformed parameters (e.g. READ without its 2 bytes) give ERR_INSTRUCTION.
* Overheating. The condition is ``temperature > Temperature Limit (11)`` (or ``force_overheat``).
  While it holds, ERR_OVERHEATING is set in every status packet. If Shutdown (18) has that bit
  when it occurs, torque is latched off (Torque Enable reads 0, writes to it cannot turn it on);
  the latch clears on a write of 1 to Torque Enable or Torque Control Mode made once the
  temperature is back at or under the limit. A forced condition never clears. ERR_INPUT_VOLTAGE
  is reported when the model's voltage is outside the voltage limits.
* Overload. Not simulated from the physics; ``force_overload`` (the protocol server's
  ``overload`` fault) sets ERR_OVERLOAD in every status packet and, if Shutdown (18) has that bit
  (the default 36 has both), latches torque off exactly as overheating does; it never clears.
  The e-Manual's Alarm Shutdown resets Torque Limit (34) to 0 instead ("the motor output becomes
  0 %"); this emulator latches Torque Enable. Either way the horn gets no torque and Goal Torque
  writes do not move it.
* Bad checksums. The server frames the stream itself (not with ``PacketReader``, which drops such
  frames): a frame with a bad checksum is consumed whole (by its LEN) and, if it carries this
  servo's id, answered with an empty status carrying ERR_CHECKSUM (plus the condition bits); it is
  not executed. Broadcast and other ids get no reply. A partial frame left unfinished for
  ``INTERBYTE_TIMEOUT_S`` is dropped, byte by byte, so a corrupted LEN cannot stall the bus.
* Replies. Status Return Level (16) decides: PING always; READ / BULK_READ at level >= 1; others
  at level 2; nothing for broadcast (except our part of BULK_READ). The Return Delay Time (5,
  2 us per unit, default 250 = 0.5 ms) is slept by :class:`DxlServer` before each reply (it is
  cheap: the thread sleeps); :meth:`ControlTable.handle` itself never sleeps.
* SYNC_WRITE / BULK_READ: only this servo's item is executed / answered. On a real bus a servo
  whose BULK_READ item is not first waits for the previous servos' replies; this one answers at
  once (it is alone on its pty). RESET restores the factory table (id 1, as a real servo).
  Baud Rate (4) is stored only: a pty has no baud rate.
* The model is advanced to ``now`` in equal steps of at most ``MAX_STEP_S`` (5 ms) before every
  packet, and by the server on every wake-up (at least every ``SELECT_TIMEOUT_S``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.model import MX64Model
from taskforge.errors import ConfigError, ProtocolError

MAX_STEP_S = 0.005
INTERBYTE_TIMEOUT_S = 0.05

#: Valid values of the writable fields (inclusive). Voltage limits accept up to 250 because the
#: manual and SenseAct disagree on the default (protocols.md: "check").
LIMITS: dict[str, tuple[int, int]] = {
    "id": (0, p1.MAX_ID), "baud_rate": (0, 254), "return_delay_time": (0, 254),
    "cw_angle_limit": (0, 4095), "ccw_angle_limit": (0, 4095), "temperature_limit": (0, 99),
    "min_voltage_limit": (50, 250), "max_voltage_limit": (50, 250), "max_torque": (0, 1023),
    "status_return_level": (0, 2), "alarm_led": (0, 127), "shutdown": (0, 127),
    "multi_turn_offset": (0, 0xFFFF), "resolution_divider": (1, 4), "torque_enable": (0, 1),
    "led": (0, 1), "d_gain": (0, 254), "i_gain": (0, 254), "p_gain": (0, 254),
    "goal_position": (0, 4095), "moving_speed": (0, 2047), "torque_limit": (0, 1023),
    "lock": (0, 1), "punch": (0, 1023), "current": (0, 4095),
    "torque_control_mode_enable": (0, 1), "goal_torque": (0, 2047), "goal_acceleration": (0, 254),
}  # fmt: skip

#: Field name owning each address of the table (None: reserved).
_OWNER: list[str | None] = [None] * ct.TABLE_SIZE
for _name, _entry in ct.TABLE.items():
    for _addr in range(_entry.address, _entry.address + _entry.size):
        _OWNER[_addr] = _name


def checksum_ok(frame: bytes) -> bool:
    """Whether a complete frame's checksum byte matches ID..last parameter."""
    return len(frame) >= 6 and p1.checksum(frame[2:-1]) == frame[-1]


class ControlTable:
    """One simulated MX-64: the 74-byte Protocol 1.0 control table backed by an MX64Model.

    ``on_goal_torque(now, goal_ma)`` is called after every accepted write of Goal Torque.
    """

    def __init__(
        self,
        model: MX64Model | None = None,
        *,
        dxl_id: int = 1,
        force_overheat: bool = False,
        force_overload: bool = False,
        on_goal_torque: Callable[[float, float], None] | None = None,
    ):
        self.model = model if model is not None else MX64Model()
        self.force_overheat = force_overheat
        self.force_overload = force_overload
        self.on_goal_torque = on_goal_torque
        self.memory = bytearray(ct.TABLE_SIZE)
        self._t: float | None = None
        self._factory_reset()
        self.memory[ct.TABLE["id"].address] = dxl_id

    def _factory_reset(self) -> None:
        for name, entry in ct.TABLE.items():
            self.memory[entry.address : entry.address + entry.size] = ct.encode_field(
                name, entry.default
            )
        self._latched = False
        self._pending: tuple[int, bytes] | None = None
        self._refresh()
        self._update_safety()

    # -- fields and state ---------------------------------------------------------------------
    def field(self, name: str) -> int:
        """Current stored value of a field (RAM fields as of the last refresh)."""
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
    def overheated(self) -> bool:
        return self.force_overheat or self.model.temperature_c > self.field("temperature_limit")

    @property
    def overloaded(self) -> bool:
        return self.force_overload

    @property
    def shutdown_latched(self) -> bool:
        """Torque is off because of an alarm shutdown (see the module docstring)."""
        return self._latched

    def force(self, *, overheat: bool | None = None, overload: bool | None = None) -> None:
        """Force a device fault condition on (or off) now; its alarm shutdown, if Shutdown (18)
        has the bit, takes effect at once (not only at the next model step)."""
        if overheat is not None:
            self.force_overheat = overheat
        if overload is not None:
            self.force_overload = overload
        self._update_safety()

    def goal_current_ma(self) -> float:
        """The current the model is driven with (0 outside torque control mode)."""
        if not self.field("torque_control_mode_enable"):
            return 0.0
        cap = min(self.field("torque_limit"), self.field("max_torque")) * units.MA_PER_TORQUE_UNIT
        return max(-cap, min(cap, units.goal_torque_to_ma(self.field("goal_torque"))))

    def _alarms(self) -> int:
        """The alarm bits (overheating, overload) whose condition holds now."""
        return (p1.ERR_OVERHEATING if self.overheated else 0) | (
            p1.ERR_OVERLOAD if self.overloaded else 0)

    def _update_safety(self) -> None:
        if self._alarms() & self.field("shutdown"):
            self._latched = True
        if self._latched:
            self._set("torque_enable", 0)
        self.model.torque_enabled = bool(self.field("torque_enable")) and not self._latched

    def _refresh(self) -> None:
        m = self.model
        self._set("present_position", units.rad_to_ticks(m.position_rad))
        self._set("present_speed", units.rad_s_to_speed(m.velocity_rad_s))
        self._set("present_load", units.fraction_to_load(m.load))
        self._set("present_voltage", min(255, max(0, round(m.voltage_v * 10.0))))
        self._set("present_temperature", min(255, max(0, round(m.temperature_c))))
        self._set("current", units.ma_to_current(m.current_ma))
        self._set("moving", int(abs(m.velocity_rad_s) >= units.RAD_S_PER_SPEED_UNIT))
        self._set("registered", int(self._pending is not None))

    def error_bits(self, base: int = 0) -> int:
        """``base`` plus the condition bits (overheating, overload, input voltage) of a status
        packet."""
        bits = base | self._alarms()
        volts10 = self.model.voltage_v * 10.0
        if not self.field("min_voltage_limit") <= volts10 <= self.field("max_voltage_limit"):
            bits |= p1.ERR_INPUT_VOLTAGE
        return bits

    # -- time ---------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Advance the model to ``now`` (first call only sets the clock) in steps <= 5 ms."""
        if self._t is None:
            self._t = now
            return
        dt = now - self._t
        if dt <= 0.0:
            return
        n = max(1, math.ceil(dt / MAX_STEP_S - 1e-9))
        h = dt / n
        goal = self.goal_current_ma()
        for _ in range(n):
            self.model.step(goal, h)
            self._update_safety()
        self._t = now

    # -- memory access ------------------------------------------------------------------------
    def read(self, address: int, length: int) -> bytes:
        """Bytes ``address..address+length-1`` with fresh RAM fields (zeros past addr 73)."""
        self._refresh()
        data = bytes(self.memory[address : address + length])
        return data + bytes(length - len(data))

    def write(self, address: int, data: bytes, now: float, *, apply: bool = True) -> int:
        """Write ``data`` at ``address``; return 0 or ERR_RANGE (nothing changed)."""
        end = address + len(data)
        if not data or end > ct.TABLE_SIZE:
            return p1.ERR_RANGE
        names = list(dict.fromkeys(_OWNER[address:end]))
        if None in names or not all(ct.TABLE[n].writable for n in names):
            return p1.ERR_RANGE
        if self.field("lock") and any(ct.TABLE[n].eeprom or n == "lock" for n in names):
            return p1.ERR_RANGE
        scratch = bytearray(self.memory)
        scratch[address:end] = data
        for name in names:
            low, high = LIMITS[name]
            if not low <= ct.read_field(scratch, name) <= high:
                return p1.ERR_RANGE
        if "goal_torque" in names:
            cap = min(ct.read_field(scratch, "torque_limit"), ct.read_field(scratch, "max_torque"))
            if ct.read_field(scratch, "goal_torque") & 0x3FF > cap:
                return p1.ERR_RANGE
        if apply:
            self._apply(scratch, names, now)
        return 0

    def _apply(self, scratch: bytearray, names: list[str], now: float) -> None:
        self.memory[:] = scratch
        mode_on = "torque_control_mode_enable" in names and self.field("torque_control_mode_enable")
        if mode_on:
            self._set("torque_enable", 1)
        enable = mode_on or ("torque_enable" in names and self.field("torque_enable"))
        if enable and self._latched and not self._alarms():
            self._latched = False
        self._update_safety()
        if "goal_torque" in names and self.on_goal_torque is not None:
            self.on_goal_torque(now, units.goal_torque_to_ma(self.field("goal_torque")))

    # -- packets ------------------------------------------------------------------------------
    def replies_to(self, instruction: int) -> bool:
        """Whether the Status Return Level lets a unicast ``instruction`` be answered."""
        level = self.field("status_return_level")
        if instruction == p1.PING:
            return True
        if instruction in (p1.READ, p1.BULK_READ):
            return level >= 1
        return level >= 2

    def handle_frame(self, frame: bytes, now: float) -> bytes | None:
        """Handle one complete raw frame, answering a bad checksum as a servo does."""
        if checksum_ok(frame):
            try:
                packet = p1.decode_instruction(frame)
            except ProtocolError:
                return None
            return self.handle(packet, now)
        self.advance(now)
        if frame[2] != self.dxl_id or not self.replies_to(frame[4]):
            return None
        return p1.encode_status(self.dxl_id, self.error_bits(p1.ERR_CHECKSUM))

    def handle(self, packet: p1.InstructionPacket, now: float) -> bytes | None:
        """Execute one instruction at time ``now``; return the status packet or None."""
        self.advance(now)
        own = self.dxl_id
        inst, params = packet.instruction, bytes(packet.params)
        if inst == p1.SYNC_WRITE:
            self._sync_write(params, now)
            return None
        if inst == p1.BULK_READ:
            return self._bulk_read(params)
        if packet.id not in (own, p1.BROADCAST_ID):
            return None
        data, error = b"", 0
        if inst == p1.PING:
            pass
        elif inst == p1.READ:
            if len(params) != 2:
                error = p1.ERR_INSTRUCTION
            elif not 1 <= params[1] <= p1.MAX_PARAMS:
                error = p1.ERR_RANGE
            else:
                data = self.read(params[0], params[1])
        elif inst in (p1.WRITE, p1.REG_WRITE):
            if len(params) < 2:
                error = p1.ERR_INSTRUCTION
            else:
                error = self.write(params[0], params[1:], now, apply=inst == p1.WRITE)
                if inst == p1.REG_WRITE and not error:
                    self._pending = (params[0], params[1:])
        elif inst == p1.ACTION:
            if self._pending is None:
                error = p1.ERR_INSTRUCTION
            else:
                (address, pending), self._pending = self._pending, None
                error = self.write(address, pending, now)
        elif inst == p1.RESET:
            self._factory_reset()
        else:
            error = p1.ERR_INSTRUCTION
        if packet.id == p1.BROADCAST_ID or not self.replies_to(inst):
            return None
        return p1.encode_status(own, self.error_bits(error), data)

    def _sync_write(self, params: bytes, now: float) -> None:
        if len(params) < 2 or params[1] < 1 or (len(params) - 2) % (params[1] + 1):
            return
        address, size = params[0], params[1]
        for i in range(2, len(params), size + 1):
            if params[i] == self.dxl_id:
                self.write(address, params[i + 1 : i + 1 + size], now)
                return

    def _bulk_read(self, params: bytes) -> bytes | None:
        if len(params) < 4 or (len(params) - 1) % 3 or not self.replies_to(p1.BULK_READ):
            return None
        for i in range(1, len(params), 3):
            length, dxl_id, address = params[i : i + 3]
            if dxl_id == self.dxl_id and 1 <= length <= p1.MAX_PARAMS:
                return p1.encode_status(dxl_id, self.error_bits(), self.read(address, length))
        return None


class InstructionFramer:
    """Split an instruction byte stream into complete frames, checksum NOT checked.

    Like :class:`~taskforge.devices.dxl.protocol.PacketReader` in its header search (an extra
    ``FF`` before the id is a header byte; LEN < 2 skips a byte), but a complete frame is returned
    whatever its checksum, so that the servo can answer it with ERR_CHECKSUM.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded_bytes = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        while True:
            start = buf.find(p1.HEADER)
            if start < 0:
                keep = 1 if buf[-1:] == b"\xff" else 0
                self._discard(len(buf) - keep)
                return frames
            self._discard(start)
            if len(buf) < 4:
                return frames
            if buf[2] == 0xFF or buf[3] < p1.MIN_LEN:
                self._discard(1)
                continue
            end = 4 + buf[3]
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


def check_option(name: str, ok: bool, expected: str, found: object) -> None:
    if not ok:
        raise ConfigError(name, expected, found)
