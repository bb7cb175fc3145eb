"""A simulated MX-64 (Protocol 1.0) behind the real wire protocol, on a virtual serial port.

:class:`ControlTable` is the servo (control table + :class:`~taskforge.devices.dxl.model.MX64Model`)
with a pure ``handle(packet, now) -> reply bytes | None``; :class:`DxlServer` serves it in real
time on a pty so that the real driver, ``serial.Serial`` or any other tool can talk to it;
:func:`main` is the ``taskforge sim dxl`` CLI and :func:`serve_subprocess` runs that CLI as a child
process (for tests that must survive a SIGKILL of the client).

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
  is reported when the model's voltage is outside the voltage limits; overload is not simulated.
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

import argparse
import contextlib
import dataclasses
import math
import os
import random
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.model import MX64Model, MX64Params
from taskforge.errors import ConfigError, DeviceError, ProtocolError

MAX_STEP_S = 0.005
SELECT_TIMEOUT_S = 0.05
INTERBYTE_TIMEOUT_S = 0.05
PROG = "taskforge sim dxl"
MODULE = "taskforge.devices.dxl.server"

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
        on_goal_torque: Callable[[float, float], None] | None = None,
    ):
        self.model = model if model is not None else MX64Model()
        self.force_overheat = force_overheat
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
    def shutdown_latched(self) -> bool:
        """Torque is off because of an overheating shutdown (see the module docstring)."""
        return self._latched

    def goal_current_ma(self) -> float:
        """The current the model is driven with (0 outside torque control mode)."""
        if not self.field("torque_control_mode_enable"):
            return 0.0
        cap = min(self.field("torque_limit"), self.field("max_torque")) * units.MA_PER_TORQUE_UNIT
        return max(-cap, min(cap, units.goal_torque_to_ma(self.field("goal_torque"))))

    def _update_safety(self) -> None:
        if self.overheated and self.field("shutdown") & p1.ERR_OVERHEATING:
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
        """``base`` plus the condition bits (overheating, input voltage) of a status packet."""
        bits = base
        if self.overheated:
            bits |= p1.ERR_OVERHEATING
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
        if enable and self._latched and not self.overheated:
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


def _check(name: str, ok: bool, expected: str, found: object) -> None:
    if not ok:
        raise ConfigError(name, expected, found)


class DxlServer:
    """Serve one simulated MX-64 on a pty in real time, from a background thread.

    Counters: ``requests`` (frames with a valid checksum received, answered or not),
    ``bad_checksums``, ``replies`` (status packets sent, before garbling), ``corrupted_bytes``,
    ``dropped_bytes``, ``overflow_bytes`` (reply bytes lost because nobody read the pty);
    ``commands`` lists ``(monotonic_t, goal_current_ma)`` of every accepted Goal Torque write.
    After ``no_reply_after`` seconds the servo stops answering, as with a broken TX line: frames
    are still read, counted and executed (so a safe command sent afterwards is still logged),
    but no status packet is sent. With ``record_replies`` every reply is kept in
    ``reply_log`` as ``(reply as built, bytes sent)`` for fault benchmarks.
    """

    def __init__(
        self,
        *,
        dxl_id: int = 1,
        seed: int = 0,
        position_rad: float = 0.0,
        ambient_c: float | None = None,
        corrupt_rate: float = 0.0,
        drop_rate: float = 0.0,
        no_reply_after: float | None = None,
        overheat: bool = False,
        log_path: str | os.PathLike | None = None,
        record_replies: bool = False,
    ):
        _check("dxl_id", isinstance(dxl_id, int) and 0 <= dxl_id <= p1.MAX_ID, "0..253", dxl_id)
        for name, rate in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            _check(name, 0.0 <= rate <= 1.0, "a probability in [0, 1]", rate)
        _check("position_rad", math.isfinite(position_rad), "a finite angle", position_rad)
        if ambient_c is not None:
            _check("ambient_c", math.isfinite(ambient_c), "a finite temperature", ambient_c)
        if no_reply_after is not None:
            _check("no_reply_after", no_reply_after >= 0, "seconds >= 0", no_reply_after)
        params = MX64Params()
        if ambient_c is not None:
            params = dataclasses.replace(params, ambient_c=float(ambient_c))
        model = MX64Model(params, position_rad=float(position_rad))
        self.table = ControlTable(
            model, dxl_id=dxl_id, force_overheat=overheat, on_goal_torque=self._on_goal_torque
        )
        self.corrupt_rate, self.drop_rate = float(corrupt_rate), float(drop_rate)
        self.no_reply_after = no_reply_after
        self.log_path = log_path
        self.path: str | None = None
        self.commands: list[tuple[float, float]] = []
        self.reply_log: list[tuple[bytes, bytes]] | None = [] if record_replies else None
        self.requests = self.bad_checksums = self.replies = 0
        self.corrupted_bytes = self.dropped_bytes = self.overflow_bytes = 0
        self.lock = threading.Lock()
        self._rng = random.Random(seed)
        self._log: IO[str] | None = None
        self._fds: list[int] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._deadline = math.inf

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> str:
        """Open the pty and start serving; return the slave's path (idempotent while running)."""
        if self._thread is not None:
            return self.path  # type: ignore[return-value]
        if self.log_path is not None:
            self._log = open(self.log_path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
        master, slave = os.openpty()
        wake_r, wake_w = os.pipe()
        self._fds = [master, slave, wake_r, wake_w]
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.path = os.ttyname(slave)
        now = time.monotonic()
        self.table.advance(now)
        if self.no_reply_after is not None:
            self._deadline = now + self.no_reply_after
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="dxl-server", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        """Stop the thread, close the pty and the log (idempotent)."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            with contextlib.suppress(OSError):
                os.write(self._fds[3], b"x")
            thread.join(timeout=2.0)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds = []
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> DxlServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        master, wake_r = self._fds[0], self._fds[2]
        framer = InstructionFramer()
        last_rx = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master, wake_r], [], [], SELECT_TIMEOUT_S)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            frames: list[bytes] = []
            if master in ready:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO without a slave: never spin on it
                    time.sleep(SELECT_TIMEOUT_S)
                    data = b""
                if data:
                    last_rx = now
                    frames = framer.feed(data)
            elif framer.pending and now - last_rx > INTERBYTE_TIMEOUT_S:
                frames = framer.expire()
            with self.lock:
                self.table.advance(now)
                for frame in frames:
                    self._on_frame(master, frame, now)

    def _on_frame(self, master: int, frame: bytes, now: float) -> None:
        if checksum_ok(frame):
            self.requests += 1
        else:
            self.bad_checksums += 1
        reply = self.table.handle_frame(frame, now)
        if reply is None or now >= self._deadline:
            return
        delay = self.table.return_delay_s
        if delay > 0.0:
            time.sleep(delay)
        self.replies += 1
        sent = self._garble(reply)
        if self.reply_log is not None:
            self.reply_log.append((reply, sent))
        self._send(master, sent)

    def _garble(self, reply: bytes) -> bytes:
        if not (self.corrupt_rate or self.drop_rate):
            return reply
        rng, out = self._rng, bytearray()
        for byte in reply:
            if self.drop_rate and rng.random() < self.drop_rate:
                self.dropped_bytes += 1
                continue
            if self.corrupt_rate and rng.random() < self.corrupt_rate:
                byte ^= 1 << rng.randrange(8)
                self.corrupted_bytes += 1
            out.append(byte)
        return bytes(out)

    def _send(self, master: int, data: bytes) -> None:
        """Write a reply; if nobody reads the pty for 50 ms, the rest is lost (as on a wire)."""
        view = memoryview(data)
        deadline = time.monotonic() + 0.05
        while view:
            try:
                view = view[os.write(master, view) :]
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                select.select([], [master], [], remaining)
            except OSError:
                break
        self.overflow_bytes += len(view)

    def _on_goal_torque(self, now: float, goal_ma: float) -> None:
        self.commands.append((now, goal_ma))
        if self._log is not None:
            self._log.write(f"{now:.6f},{goal_ma:.1f}\n")
            self._log.flush()


# -- CLI ------------------------------------------------------------------------------------
class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one readable line instead of usage + error
        raise _UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Serve a simulated MX-64 (Protocol 1.0) on a pty.")
    p.add_argument("--id", type=int, default=1, help="servo id (0..253, default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruption/drop draws")
    p.add_argument("--position-deg", type=float, default=0.0, help="initial angle, degrees")
    p.add_argument("--ambient-c", type=float, default=None, help="ambient temperature, C")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="P(bit flip) per reply byte")
    p.add_argument("--drop-rate", type=float, default=0.0, help="P(drop) per reply byte")
    p.add_argument("--no-reply-after", type=float, default=None, help="go silent after S seconds")
    p.add_argument("--overheat", action="store_true", help="force the overheating condition")
    p.add_argument("--log", default=None, help="append 't_s,goal_ma' per Goal Torque write")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    return p


_FLAGS = {"dxl_id": "--id", "position_rad": "--position-deg"}


def main(argv: list[str] | None = None) -> int:
    """``taskforge sim dxl``: print the pty path, serve until SIGINT/SIGTERM or --duration."""
    try:
        args = _parser().parse_args(argv)
        if args.duration is not None and not args.duration >= 0:
            raise _UsageError(f"--duration: expected seconds >= 0, found {args.duration}")
        server = DxlServer(
            dxl_id=args.id, seed=args.seed, position_rad=math.radians(args.position_deg),
            ambient_c=args.ambient_c, corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate,
            no_reply_after=args.no_reply_after, overheat=args.overheat, log_path=args.log,
        )  # fmt: skip
        if args.log is not None:
            try:
                open(args.log, "a").close()
            except OSError as exc:
                raise _UsageError(f"--log: cannot append to {args.log}: {exc.strerror}") from exc
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except ConfigError as exc:
        flag = _FLAGS.get(exc.path, "--" + exc.path.replace("_", "-"))
        print(f"{PROG}: error: {flag}: expected {exc.expected}, found {exc.found}", file=sys.stderr)
        return 2
    except _UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    stopped: list[int] = []  # a signal handler only appends: nothing it could deadlock on
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda signum, _frame: stopped.append(signum))
    try:
        print(server.start(), flush=True)
        end = math.inf if args.duration is None else time.monotonic() + args.duration
        while not stopped and (left := end - time.monotonic()) > 0:
            time.sleep(min(0.05, left))
    finally:
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(
        f"{PROG}: stopped after {server.requests} requests, {server.replies} replies, "
        f"{server.bad_checksums} bad checksums",
        file=sys.stderr,
    )
    return 0


@contextlib.contextmanager
def serve_subprocess(
    args: Sequence[str] = (), timeout: float = 10.0
) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run ``python -m taskforge.devices.dxl.server *args``; yield ``(pty_path, process)``.

    The child is always terminated on exit (SIGTERM, then SIGKILL after ``timeout``).
    Raises :class:`DeviceError` if no path line comes within ``timeout`` seconds.
    """
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[3])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", MODULE, *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, env=env,
        )  # fmt: skip
        try:
            yield _read_path(proc, err, timeout), proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            proc.stdout.close()  # type: ignore[union-attr]


def _read_path(proc: subprocess.Popen, err: IO[bytes], timeout: float) -> str:
    fd = proc.stdout.fileno()  # type: ignore[union-attr]
    deadline = time.monotonic() + timeout
    line = b""
    while b"\n" not in line:
        remaining = deadline - time.monotonic()
        ready = select.select([fd], [], [], remaining)[0] if remaining > 0 else []
        chunk = os.read(fd, 4096) if ready else b""
        if not chunk:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(0.5 if ready else 0.0)
            err.seek(0)
            tail = err.read().decode(errors="replace").strip().splitlines()[-1:]
            state = "still running" if proc.poll() is None else f"exit code {proc.returncode}"
            why = "no pty path line" if ready else f"no pty path line within {timeout} s"
            raise DeviceError(PROG, f"{why} ({state}; stderr: {' '.join(tail) or 'empty'})")
        line += chunk
    return line.split(b"\n", 1)[0].decode().strip()


if __name__ == "__main__":
    raise SystemExit(main())
