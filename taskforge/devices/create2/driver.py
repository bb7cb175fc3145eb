"""The real iRobot Create 2 driver over a serial port (Open Interface), as the study ran it.

:meth:`Create2Driver.open` runs the study's connection sequence (protocols.md section 2): open the
port at ``baud`` 8N1, pulse BRC (RTS) high-low-high, Reset, wait ``boot_wait_s`` draining the
boot banner, Start, Safe, then Stream :data:`~taskforge.devices.create2.device.STREAM_IDS`, and
wait for the first valid frame. From then on the robot pushes one frame every 15 ms and one
read-write cycle is one received frame followed by this cycle's OI commands
(:class:`~taskforge.devices.create2.commands.Planner`: normally one Drive Direct, right wheel
first). Bytes are framed and parsed only by :mod:`taskforge.devices.create2.protocol`; this
module moves them and keeps score.

Failures: a corrupt frame (checksum, n or packet ids, a value out of its packet's range) is
dropped by the :class:`~taskforge.devices.create2.protocol.StreamReader`, counted, and the reader
resynchronises on the next 19; the cycle waits for the next valid frame. Stream slots that
brought no valid frame (lost or refused) are estimated from arrival times in ``missed_frames``.
A stall (no byte for half of ``silence_s``) re-requests the stream once, after Drive Direct
(0, 0) (a robot that stopped streaming on its own resumes; counted in ``retries``). No byte for
``silence_s`` (the re-request in vain), no valid frame for ``bad_stream_s``, or any error of the
port itself (the adapter unplugged, the pty hung up), raises :class:`DeviceError` naming the
port. What each injected fault of the protocol server leads to:
:mod:`taskforge.devices.create2.server`. The OI checksum is a mod-256 sum: two bit flips in the
same bit position of two bytes can cancel (at 1 % flipped bits per byte, about 0.1 % of the
66-byte frames), and such a frame is accepted when its values stay in range; nothing on the
wire can detect it.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

import serial

from taskforge.devices.base import Command, Driver
from taskforge.devices.create2 import protocol as oi
from taskforge.devices.create2.commands import Planner
from taskforge.devices.create2.device import STOP, STREAM_IDS, fields_from_values
from taskforge.errors import DeviceError

#: Odometry one stream period can hold: 500 mm/s x 15 ms = 7.5 mm, and a spin at 500 mm/s per
#: wheel on the 235 mm wheel base 15 ms x 4.26 rad/s = 3.7 deg; with a frame or two of slack.
MAX_DISTANCE_MM = 16
MAX_ANGLE_DEG = 8
STAT_KEYS = (
    "ok",
    "skipped",
    "checksum_errors",
    "bad_frames",
    "implausible",
    "discarded_bytes",
    "resyncs",
    "timeouts",
    "mode_changes",
    "passive_transitions",
    "commands",
    "wake_unsupported",
    "implausible_odometry",
    "retries",
    "missed_frames",
)
#: Counters of the stream reader mirrored into :attr:`Create2Driver.stats`.
_READER_KEYS = ("checksum_errors", "bad_frames", "implausible", "discarded_bytes", "resyncs")
_PORT_ERRORS = (OSError, serial.SerialException)
#: pyserial's read timeout: the longest a read blocks before the driver checks its deadline.
_READ_TIMEOUT_S = 0.005
#: After the boot wait, the banner counts as over once the line has been quiet this long...
_QUIET_S = 0.03
#: ...or at the latest this long after the boot wait (a robot that keeps talking).
_QUIET_MAX_S = 1.0
#: Pause after Start and after Safe before the next command (the OI needs a moment to change
#: modes; the OI specification recommends waiting between mode commands).
_MODE_WAIT_S = 0.02
#: Banner text kept (the end of it) for diagnostics.
_BANNER_KEEP = 2048
#: A stall of the stream (no byte) this fraction of ``silence_s`` long re-requests the stream
#: once (Drive Direct (0, 0), then Stream): a robot that stopped streaming on its own resumes
#: before ``silence_s``, when the DeviceError would come.
_RESTREAM_AT = 0.5
#: Each exchange waits at least this long for a frame, even when the silence deadline counted
#: from the previous frame has passed (a caller that paused must still read what is buffered).
_MIN_WAIT_S = 2 * oi.STREAM_PERIOD_S


class Create2Driver(Driver):
    """:class:`~taskforge.devices.base.Driver` of one Create 2 streaming ``STREAM_IDS`` (the
    device's packet list) every 15 ms.

    ``exchange((mode, right_mm_s, left_mm_s))`` blocks until a new valid frame, returns its
    packet fields (:func:`~taskforge.devices.create2.device.fields_from_values`, the layout of
    :data:`~taskforge.devices.create2.device.PACKET_FIELDS`) and writes this cycle's commands.
    When several frames are buffered (a late cycle), the newest is used and the others are
    counted in ``skipped``; mode changes are tracked over every valid frame, skipped or not.
    It never returns ``None``: a cycle without a valid frame keeps waiting, up to ``silence_s``
    after the previous valid frame, then raises :class:`DeviceError`.

    ``stats``: ``ok`` (frames returned), ``skipped``, the reader's ``checksum_errors``,
    ``bad_frames`` (wrong n or packet ids), ``implausible`` (a value out of its packet's range),
    ``discarded_bytes`` and ``resyncs``; ``timeouts`` (silences, at most one: it ends the
    driver), ``mode_changes`` and ``passive_transitions`` (Safe -> Passive: docking, a wheel
    drop, a cliff, a Seek Dock), ``commands`` (OI commands written by exchange) and
    ``wake_unsupported`` (the port cannot drive RTS, e.g. a pty: no BRC pulse) and
    ``retries`` (stream re-requests after a stall, at most one per stall).

    ``last_frame`` is the newest valid :class:`~taskforge.devices.create2.protocol.Frame`,
    ``oi_mode`` its mode, ``banner`` the end of the text the robot printed after Reset.
    Nothing is opened before :meth:`open`, so an unopened driver pickles (spawn).
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = oi.DEFAULT_BAUD,
        wake: bool = True,
        boot_wait_s: float = 5.0,
        silence_s: float = 0.1,
        start_timeout_s: float = 1.0,
        wake_pulse_s: float = 0.1,
        redundant: bool = True,
        bad_stream_s: float = 1.0,
    ):
        if baud not in (oi.DEFAULT_BAUD, 19200):
            raise ValueError(f"baud must be 115200 or 19200, got {baud!r}")
        for name, value in (("boot_wait_s", boot_wait_s), ("wake_pulse_s", wake_pulse_s)):
            if not (isinstance(value, (int, float)) and 0.0 <= value < math.inf):
                raise ValueError(f"{name} must be seconds >= 0, got {value!r}")
        for name, value in (("silence_s", silence_s), ("start_timeout_s", start_timeout_s)):
            if not (isinstance(value, (int, float)) and 0.0 < value < math.inf):
                raise ValueError(f"{name} must be seconds > 0, got {value!r}")
        self.port = port
        self.baud = baud
        self.wake = bool(wake)
        self.boot_wait_s = float(boot_wait_s)
        self.silence_s = float(silence_s)
        #: bytes keep coming but no valid frame among them for this long: a DeviceError (a
        #: noisy line that loses most frames still runs; a wrong baud or a broken line fails)
        self.bad_stream_s = max(float(bad_stream_s), self.silence_s)
        self.start_timeout_s = float(start_timeout_s)
        self.wake_pulse_s = float(wake_pulse_s)
        self.ids: tuple[int, ...] = STREAM_IDS
        #: every frame carries the packets a second time and the copies must agree
        #: (:func:`protocol.redundant`: what the 8-bit checksum misses, they catch)
        self.streamed, self.repeat = (oi.redundant(STREAM_IDS) if redundant
                                      else (STREAM_IDS, ()))
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self.rx_time = 0.0
        self.last_frame: oi.Frame | None = None
        self.oi_mode: int | None = None
        self.banner = ""
        self._serial: serial.Serial | None = None
        self._reader = oi.StreamReader(self.ids, self.repeat)
        self._reader_base = dict.fromkeys(_READER_KEYS, 0)
        self._planner = Planner()
        self._last_valid = 0.0  # monotonic time of the newest valid frame
        self._last_byte = 0.0  # monotonic time of the newest byte
        self._restreamed: float | None = None  # when this stall's re-request went out
        self._bad_stopped = False  # the wheels were stopped in this stretch of bad frames

    def __getstate__(self) -> dict[str, Any]:
        # A copy never shares the open port: it must open() its own.
        state = self.__dict__.copy()
        state["_serial"] = None
        state["_reader"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reader = oi.StreamReader(self.ids, self.repeat)
        self._reader_base = {k: self.stats.get(k, 0) for k in _READER_KEYS}

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def missed_frames(self) -> int:
        """Stream slots (15 ms) that brought no valid frame, estimated from arrival times: lost
        frames (a dropped message) and refused ones alike (``stats["missed_frames"]``, declared
        in ``Create2.stat_keys`` so that telemetry carries it)."""
        return self.stats["missed_frames"]

    def open(self) -> None:
        """The study's connection sequence, up to the first valid frame (idempotent)."""
        if self._serial is not None:
            return
        try:
            need = oi.check_stream_fits(self.streamed, self.baud)
        except ValueError as exc:
            raise DeviceError(self.port, str(exc)) from None
        try:
            self._serial = serial.Serial(
                self.port, self.baud, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE, timeout=_READ_TIMEOUT_S, write_timeout=0.5,
                xonxoff=False, rtscts=False, dsrdtr=False,
            )  # fmt: skip
        except _PORT_ERRORS as exc:
            self._serial = None
            raise DeviceError(self.port, f"cannot open serial port: {exc}") from exc
        try:
            self._start(self._serial, need)
        except _PORT_ERRORS as exc:
            self._close_port()
            raise DeviceError(self.port, f"serial port failed during start-up: {exc}") from exc
        except BaseException:
            self._close_port()
            raise

    def _start(self, ser: serial.Serial, frame_bytes: int) -> None:
        if self.wake:
            self._pulse_brc(ser)
        ser.reset_input_buffer()
        ser.write(oi.reset())
        self._drain_banner(ser)
        ser.write(oi.start())
        time.sleep(_MODE_WAIT_S)
        ser.write(oi.safe())
        time.sleep(_MODE_WAIT_S)
        # Whatever came meanwhile is not the stream: start framing on a clean line.
        ser.reset_input_buffer()
        self._reader.reset()
        self._planner.forget()
        self._restreamed = None
        ser.write(oi.stream(self.streamed))
        self._last_byte = time.monotonic()
        deadline = self._last_byte + self.start_timeout_s
        frames = self._read_frames(ser, deadline, silence=self.start_timeout_s)
        if not frames:
            raise DeviceError(
                self.port,
                f"no valid stream frame ({frame_bytes} bytes of packets {list(self.ids)}) within "
                f"{self.start_timeout_s:g} s of the Stream command (is a Create 2 on this port, "
                f"awake, at {self.baud} baud?{self._last_error()})",
            )
        self.stats["skipped"] += len(frames) - 1
        self._note_frames(frames, first=True)
        self.rx_time = self._last_valid = self._last_byte = time.monotonic()

    def _pulse_brc(self, ser: serial.Serial) -> None:
        """BRC (wired to RTS) high, low, high: wakes a sleeping robot. A port that cannot drive
        RTS (a pty, some adapters) is counted in ``wake_unsupported`` and skipped."""
        try:
            for level in (True, False, True):
                ser.rts = level
                time.sleep(self.wake_pulse_s)
        except _PORT_ERRORS:
            self.stats["wake_unsupported"] += 1

    def _drain_banner(self, ser: serial.Serial) -> None:
        """Read (and keep the end of) what the robot prints while it boots after Reset: for
        ``boot_wait_s``, then until the line has been quiet for a moment."""
        text = bytearray()
        now = time.monotonic()
        end = now + self.boot_wait_s
        cap = end + _QUIET_MAX_S
        last = now
        while True:
            data = ser.read(max(1, ser.in_waiting))
            now = time.monotonic()
            if data:
                last = now
                text += data
                del text[:-_BANNER_KEEP]
            if now >= cap or (now >= end and now - last >= _QUIET_S):
                break
        self.banner = text.decode("ascii", errors="replace")

    def close(self) -> None:
        """Drive Direct (0, 0), pause the stream, close the port; never raises (idempotent)."""
        if self._serial is None:
            return
        self.send_safe()
        self._quiet(lambda: self._write(oi.pause_stream()))
        self._close_port()

    def rescue(self) -> None:
        """Drive Direct (0, 0) at once on a raw port (the robot is in Safe mode: the dead loop
        was driving it), then pause the stream and close: no Reset, no boot wait (``open``
        would leave the wheels turning for ``boot_wait_s``)."""
        try:
            ser = serial.Serial(self.port, self.baud, timeout=_READ_TIMEOUT_S, write_timeout=0.5)
        except _PORT_ERRORS as exc:
            raise DeviceError(self.port, f"cannot open serial port: {exc}") from exc
        try:
            ser.write(oi.drive_direct(0, 0))
            ser.write(oi.pause_stream())
            ser.flush()
        except _PORT_ERRORS as exc:
            raise DeviceError(self.port, f"serial port failed: {exc}") from exc
        finally:
            with contextlib.suppress(*_PORT_ERRORS):
                ser.close()

    #: set by the device loop (:class:`~taskforge.runtime.device_loop.CommandGate`): every
    #: write goes out through it, and once it is closed, those of ``exchange`` are Drive (0, 0)
    gate: Any = None

    def send_safe_now(self) -> bool:
        """Drive Direct (0, 0) at once from another thread (the device loop's parent watcher,
        holding the gate's lock) while ``exchange`` may be reading in the loop's thread: the
        serial link is full duplex. Never raises; True if written."""
        if self._serial is None or (self.gate is not None and self.gate.torn):
            return False  # not open, or a write was cut short: the robot would misread this
        try:
            self._write(oi.drive_direct(0, 0))  # through the gate: a partial write marks it torn
        except Exception:
            return False
        return True

    def send_safe(self) -> None:
        """Drive Direct (0, 0) on the open port, if there is one; never raises."""
        if self._serial is not None:
            self._quiet(lambda: self._write(oi.drive_direct(0, 0)))

    # -- the read-write cycle -----------------------------------------------------------------
    def exchange(self, command: Command) -> tuple[float, ...]:
        """Wait for the next valid frame, write this cycle's commands, return the frame's
        packet fields."""
        ser = self._require_open()
        try:
            now = time.monotonic()
            deadline = max(self._last_valid + self.bad_stream_s, now + _MIN_WAIT_S)
            frames = self._read_frames(ser, deadline, restream=True)
            if not frames:
                self.stats["timeouts"] += 1
                raise DeviceError(self.port, self._no_frame_reason() + self._last_error())
            now = time.monotonic()
            self.stats["missed_frames"] += _missed(now - self._last_valid, len(frames))
            self.rx_time = self._last_valid = now
            self._restreamed = None
            self._bad_stopped = False
            self.stats["skipped"] += len(frames) - 1
            frame = self._note_frames(frames)
            actions = self._planner.plan(_finite(command), frame.values["oi_mode"])
            if actions:
                self._write(b"".join(_encode(a) for a in actions))
                self.stats["commands"] += len(actions)
        except _PORT_ERRORS as exc:
            # The port may still carry a write (a read error, a write timeout): stop the wheels
            # before closing it, since nothing can command the robot afterwards.
            with contextlib.suppress(Exception):
                ser.write(oi.drive_direct(0, 0))
            self._close_port(ser)
            raise DeviceError(self.port, f"serial port failed: {exc}") from exc
        self.stats["ok"] += 1
        return fields_from_values(frame.values)

    def _read_frames(self, ser: serial.Serial, deadline: float,
                     silence: float | None = None, restream: bool = False) -> list[oi.Frame]:
        """Read until at least one valid frame, then take what else is already buffered;
        ``[]`` if ``deadline`` passes first. With ``restream``, a stall of the stream re-requests
        it once (:meth:`_restream`)."""
        reader = self._reader
        frames: list[oi.Frame] = []
        silence = silence or self.silence_s
        try:
            while True:
                waiting = ser.in_waiting
                if frames and not waiting:
                    return frames
                data = ser.read(waiting or 1)
                now = time.monotonic()
                if data:
                    self._last_byte = now
                    frames += self._plausible(reader.feed(data))
                    if not frames and now >= deadline:
                        return frames  # bytes, but none of them a valid frame
                    if (not frames and restream and not self._bad_stopped
                            and now - self._last_valid >= _RESTREAM_AT * silence):
                        self._stop_blind()
                elif frames or now >= min(deadline, self._last_byte + silence):
                    return frames
                elif (restream and self._restreamed is None
                      and now - self._last_byte >= _RESTREAM_AT * silence):
                    self._restream(now)
        finally:
            self._mirror_reader()

    def _stop_blind(self) -> None:
        """Bytes arrive but no valid frame (a bad line, a wrong baud): stop the wheels once per
        bad stretch, since no command goes out without a frame and the Open Interface has no
        watchdog of its own (found by a review: it drove on blind for ``bad_stream_s``)."""
        self._bad_stopped = True
        self._write(oi.drive_direct(0, 0))  # through the gate
        self.stats["commands"] += 1

    def _restream(self, now: float) -> None:
        """The stream stalled (no byte for half of ``silence_s``): stop the wheels, since no
        command goes out without a frame, and ask for the stream again, once per stall (a robot
        that stopped streaming on its own, the ``stream_stop`` fault, resumes; counted in
        ``retries``)."""
        self._restreamed = now
        self._write(oi.drive_direct(0, 0) + oi.stream(self.streamed))  # through the gate
        self.stats["retries"] += 1
        self.stats["commands"] += 2

    def _no_frame_reason(self) -> str:
        """Why an exchange found no valid frame: a stopped stream or a bad one."""
        now = time.monotonic()
        quiet = now - self._last_byte
        if quiet < self.silence_s:
            return (f"the stream went bad: no valid frame for {now - self._last_valid:.3f} s "
                    f"(bad_stream_s {self.bad_stream_s:g})")
        why = f"the stream stopped: no byte for {quiet:.3f} s (silence_s {self.silence_s:g})"
        if self._restreamed is not None:
            why += (f"; the stream was re-requested {self._restreamed - self._last_byte:.3f} s "
                    f"into the stall, in vain (the robot is silent, off or unpowered)")
        return why

    def _plausible(self, frames: list[oi.Frame]) -> list[oi.Frame]:
        """Drop (and count) frames whose odometry no Create 2 can do in one 15 ms period: the
        distance and angle packets are the only ones the repeated copy cannot check."""
        ok = [f for f in frames if abs(f.values["distance"]) <= MAX_DISTANCE_MM
              and abs(f.values["angle"]) <= MAX_ANGLE_DEG]
        self.stats["implausible_odometry"] += len(frames) - len(ok)
        return ok

    def _note_frames(self, frames: list[oi.Frame], *, first: bool = False) -> oi.Frame:
        """Track the OI mode over ``frames`` (all valid, in stream order); return the newest."""
        for f in frames:
            mode = f.values["oi_mode"]
            prev = self.oi_mode
            if first and prev is None:
                prev = mode
            elif prev is not None and mode != prev:
                self.stats["mode_changes"] += 1
                if prev == oi.SAFE_MODE and mode == oi.PASSIVE:
                    self.stats["passive_transitions"] += 1
            self.oi_mode = mode
        self.last_frame = frames[-1]
        return frames[-1]

    def _mirror_reader(self) -> None:
        rs = self._reader.stats
        base = self._reader_base
        for key in _READER_KEYS:
            self.stats[key] = base[key] + getattr(rs, key)

    def _last_error(self) -> str:
        why = self._reader.last_error
        return f"; last stream error: {why}" if why else ""

    # -- helpers ------------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        ser = self._require_open()
        if self.gate is None:
            ser.write(data)
        else:
            self.gate.write(ser.write, data, oi.drive_direct(0, 0))

    def _require_open(self) -> serial.Serial:
        if self._serial is None:
            raise DeviceError(self.port, "driver is not open (call open() first)")
        return self._serial

    def _quiet(self, action: Callable[[], object]) -> None:
        """Best effort (safe commands on a port that may be gone)."""
        with contextlib.suppress(Exception):
            action()

    def _close_port(self, ser: serial.Serial | None = None) -> None:
        ser = ser or self._serial
        self._serial = None
        self._reader.reset()
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()


def _missed(gap_s: float, frames: int) -> int:
    """Stream slots in ``gap_s`` (since the previous valid frame) beyond the ``frames`` valid
    frames that came: half a period of arrival jitter either way is not a miss."""
    return max(0, round(gap_s / oi.STREAM_PERIOD_S) - frames)


def _finite(command: Command) -> Command:
    """``command``, or the stop command if any of its values is NaN or infinite (the device's
    safety filter already makes it so; the driver never lets one reach the wire)."""
    try:
        if all(math.isfinite(float(v)) for v in command):
            return command
    except (TypeError, ValueError):
        pass
    return STOP


def _wheel(value: float) -> int:
    """A wheel speed for Drive Direct: rounded, clamped to +-500 mm/s, non-finite -> 0."""
    v = float(value)
    if not math.isfinite(v):
        return 0
    return int(max(-oi.MAX_VELOCITY, min(oi.MAX_VELOCITY, round(v))))


def _encode(action: tuple) -> bytes:
    """The OI bytes of one :class:`~taskforge.devices.create2.commands.Planner` action."""
    kind = action[0]
    if kind == "drive_direct":
        return oi.drive_direct(_wheel(action[1]), _wheel(action[2]))
    if kind == "seek_dock":
        return oi.seek_dock()
    if kind == "safe":
        return oi.safe()
    raise ValueError(f"unknown Create 2 action {action!r}")
