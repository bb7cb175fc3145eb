"""Reset steps of wheeled robots (the Create tasks): drive at fixed or random wheel speeds for a
while, and run the robot's own seek-dock routine until docked.

The steps use the device's ``drive_command(right, left, from_safe=...)``,
``seek_dock_command()`` and ``safe_command()``, and refresh the command every read-write cycle
(a device loop replaces a command older than its timeout by the safe command).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from taskforge.errors import ConfigError, ResetFailed
from taskforge.params import param
from taskforge.parts import BuildContext, ResetContext, ResetStep
from taskforge.registry import register

#: Drive Direct's order: the right wheel first
WHEELS = ("right_mm_s", "left_mm_s")
_EPS = 1e-6


def _wheeled(ctx: BuildContext, device: str, path: str, *needs: str):
    """(device index, device) of a device with the given command methods."""
    i, dev = ctx.device(device, f"{path}.device")
    missing = [n for n in ("drive_command", *needs) if not callable(getattr(dev, n, None))]
    if missing:
        raise ConfigError(f"{path}.device", f"a wheeled robot with {', '.join(missing)} "
                          "(e.g. a create2)", device)
    return i, dev


def _check_speed(dev, wheel: str, value: float, path: str) -> None:
    limit = dev.command_limit(wheel)
    if limit is not None and not limit[0] - 1e-9 <= value <= limit[1] + 1e-9:
        raise ConfigError(path, f"a speed within the device limit [{limit[0]:g}, {limit[1]:g}] "
                          f"mm/s (the limits of device {dev.name!r})", value)


def drive_for(ctx: ResetContext, dev: int, command: tuple, duration: float, rw: float,
              stop: tuple) -> None:
    """Send ``command`` every read-write cycle for ``duration`` seconds, then ``stop``."""
    rt = ctx.runtime
    t_end = rt.now() + duration
    while rt.now() < t_end - _EPS:
        rt.send(dev, command)
        rt.advance(rw)
    rt.send(dev, stop)


# -- drive ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriveParams:
    device: str = param(doc="the robot (a create2)")
    speeds_mm_s: tuple[float, float] = param(unit="mm/s", doc="[right, left] wheel speeds")
    duration_s: float = param(gt=0.0, le=600.0, unit="s", doc="how long")
    from_safe: bool = param(True, doc="enter Safe mode first if the robot is Passive (docked)")


@register("reset", "drive")
class Drive(ResetStep):
    """Drive at ``speeds_mm_s`` ([right, left], Drive Direct's order) for ``duration_s``, then
    the device's safe command (zero speeds). With ``from_safe`` a Passive robot (docked, or
    after a seek dock) is put in Safe mode first, so that it obeys."""

    Params = DriveParams

    def __init__(self, params: DriveParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, dev = _wheeled(ctx, params.device, path)
        for k, (wheel, v) in enumerate(zip(WHEELS, params.speeds_mm_s)):
            _check_speed(dev, wheel, v, f"{path}.speeds_mm_s[{k}]")
        right, left = params.speeds_mm_s
        self._cmd = tuple(dev.drive_command(right, left, from_safe=params.from_safe))
        self._safe, self._rw = tuple(dev.safe_command()), dev.rw_cycle

    def run(self, ctx: ResetContext) -> None:
        drive_for(ctx, self._dev, self._cmd, self.params.duration_s, self._rw, self._safe)


# -- random_drive ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RandomDriveParams:
    device: str = param(doc="the robot (a create2)")
    low_mm_s: float = param(unit="mm/s", doc="lowest wheel speed")
    high_mm_s: float = param(unit="mm/s", doc="highest wheel speed")
    duration_s: float = param(gt=0.0, le=600.0, unit="s", doc="how long")
    from_safe: bool = param(True, doc="enter Safe mode first if the robot is Passive (docked)")


@register("reset", "random_drive")
class RandomDrive(ResetStep):
    """Drive for ``duration_s`` at wheel speeds drawn once per reset, uniformly and
    independently in ``[low_mm_s, high_mm_s]`` (right wheel drawn first, from the reset's
    seeded generator), then the safe command. Create-Docker after a docked episode: back away
    on a random arc, so that the robot is likely not facing the dock."""

    Params = RandomDriveParams

    def __init__(self, params: RandomDriveParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, dev = _wheeled(ctx, params.device, path)
        if not params.low_mm_s <= params.high_mm_s:
            raise ConfigError(f"{path}.high_mm_s", f"a speed at least low_mm_s "
                              f"({params.low_mm_s:g})", params.high_mm_s)
        for wheel in WHEELS:
            _check_speed(dev, wheel, params.low_mm_s, f"{path}.low_mm_s")
            _check_speed(dev, wheel, params.high_mm_s, f"{path}.high_mm_s")
        self._device = dev
        self._safe, self._rw = tuple(dev.safe_command()), dev.rw_cycle
        #: the speeds of the last run, (right, left)
        self.last_speeds: tuple[float, float] | None = None

    def run(self, ctx: ResetContext) -> None:
        p = self.params
        right = float(ctx.rng.uniform(p.low_mm_s, p.high_mm_s))
        left = float(ctx.rng.uniform(p.low_mm_s, p.high_mm_s))
        self.last_speeds = (right, left)
        cmd = tuple(self._device.drive_command(right, left, from_safe=p.from_safe))
        drive_for(ctx, self._dev, cmd, p.duration_s, self._rw, self._safe)


# -- seek_dock ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SeekDockParams:
    device: str = param(doc="the robot (a create2)")
    timeout_s: float = param(20.0, gt=0.0, le=600.0, unit="s", doc="give up after this")
    on_timeout: Literal["warn", "fail"] = param("warn", doc="warn and go on, or fail the run")
    field: str = param("home_base", doc="the charging signal (0/1): the Home Base is a "
                       "charging source (packet 34 bit 1), as the study's code read it")
    mode_field: str = param("oi_mode", doc="the Open Interface mode")
    passive: int = param(1, ge=0, doc="the mode value of Passive")


@register("reset", "seek_dock")
class SeekDock(ResetStep):
    """Run the robot's seek-dock routine until docked (the newest packet shows the charging
    signal active and the OI mode Passive) or ``timeout_s``; then the safe command (a docked
    robot, Passive, ignores it and stays docked). On timeout the routine is stopped (Safe mode,
    zero speeds) and the step warns or fails the run."""

    Params = SeekDockParams

    def __init__(self, params: SeekDockParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, dev = _wheeled(ctx, params.device, path, "seek_dock_command")
        _, self._charging = ctx.field(params.device, params.field, f"{path}.field",
                                      f"{path}.device")
        _, self._mode = ctx.field(params.device, params.mode_field, f"{path}.mode_field",
                                  f"{path}.device")
        refusal = getattr(dev, "seek_dock_refusal", lambda: None)()
        if refusal is not None:
            raise ConfigError(f"{path}.device", f"a robot allowed to seek its dock: {refusal}",
                              params.device)
        self._seek = tuple(dev.seek_dock_command())
        self._halt = tuple(dev.drive_command(0.0, 0.0, from_safe=True))
        self._safe, self._rw = tuple(dev.safe_command()), dev.rw_cycle

    def docked(self, packet) -> bool:
        return (packet is not None and packet[self._charging] > 0.0
                and packet[self._mode] == self.params.passive)

    def run(self, ctx: ResetContext) -> None:
        p, rt, dev = self.params, ctx.runtime, self._dev
        t_end = rt.now() + p.timeout_s
        while not self.docked(rt.buffer(dev).latest()):
            if rt.now() >= t_end - _EPS:
                rt.send(dev, self._halt)  # leave the routine: Safe, zero speeds
                rt.advance(self._rw)
                rt.send(dev, self._safe)
                msg = f"seek_dock {p.device}: not docked after {p.timeout_s:g} s"
                if p.on_timeout == "fail":
                    raise ResetFailed(msg)
                ctx.log.append(msg)
                return
            rt.send(dev, self._seek)
            rt.advance(self._rw)
        rt.send(dev, self._safe)
