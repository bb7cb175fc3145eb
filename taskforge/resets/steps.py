"""Reset steps: closed-loop moves and waits run between episodes, on either clock.

Each step drives devices through the runtime (``send`` + ``advance`` one read-write cycle at a
time), so the same code runs on the simulated clock and against a real robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from taskforge.errors import ConfigError, ResetFailed
from taskforge.params import param
from taskforge.parts import BuildContext, ResetContext, ResetStep
from taskforge.registry import register


def _command_index(ctx: BuildContext, device: str, command: str, path: str) -> int:
    _, dev = ctx.device(device, f"{path}.device")
    names = dev.command_names()
    if command not in names:
        from taskforge.errors import UnknownNameError

        raise UnknownNameError(f"{path}.command", f"command of {device!r}", command, names)
    return names.index(command)


@dataclass(frozen=True)
class MoveToParams:
    device: str = param(doc="device to move")
    position_deg: float = param(ge=-360.0, le=360.0, unit="deg", doc="where to go")
    field: str = param("position_rad", doc="position field (radians)")
    velocity_field: str = param("velocity_rad_s", doc="velocity field (rad/s)")
    command: str = param("goal_current_ma", doc="command field the controller drives")
    gain: float = param(2000.0, gt=0.0, doc="P gain, command units per radian")
    damping: float = param(150.0, ge=0.0, doc="D gain on velocity, command units per rad/s")
    max_command: float = param(100.0, gt=0.0, doc="|command| limit of the controller")
    tolerance_rad: float = param(0.017, gt=0.0, unit="rad")
    velocity_tolerance: float = param(0.05, gt=0.0, unit="rad/s", doc="and slower than this")
    timeout_s: float = param(5.0, gt=0.0, le=600.0, unit="s")
    on_timeout: Literal["warn", "fail"] = param("warn", doc="warn and go on, or fail the run")


@register("reset", "move_to")
class MoveTo(ResetStep):
    """PD-controller move to a position, until within tolerance and at rest, or the timeout.

    The study used a P controller (161 mA/rad) that stopped as soon as the position was within
    tolerance, while still moving; the horn then coasts past. Requiring rest, and a gain stiff
    enough to beat gearbox stiction inside the tolerance (about 27 mA for the MX-64 model:
    0.017 rad x 2000 mA/rad = 34 mA), makes the start position really the requested one."""

    Params = MoveToParams

    def __init__(self, params: MoveToParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, self._idx = ctx.field(params.device, params.field, f"{path}.field",
                                         f"{path}.device")
        _, self._vel = ctx.field(params.device, params.velocity_field, f"{path}.velocity_field")
        self._cmd = _command_index(ctx, params.device, params.command, path)
        dev = ctx.devices[params.device]
        self._hold = list(dev.hold_command())
        self._rw = dev.rw_cycle
        self.goal = math.radians(params.position_deg)
        lo, hi = dev.field_limit(params.field)
        if not lo - 1e-9 <= self.goal <= hi + 1e-9:
            raise ConfigError(f"{path}.position_deg",
                              f"a position inside the device's limits [{math.degrees(lo):g}, "
                              f"{math.degrees(hi):g}] deg", params.position_deg)

    def run(self, ctx: ResetContext) -> None:
        p, rt = self.params, ctx.runtime
        t_end = rt.now() + p.timeout_s
        err = vel = math.inf
        while rt.now() < t_end:
            packet = rt.buffer(self._dev).latest()
            # the shorter way around (the position wraps at +-pi)
            err = (self.goal - packet[self._idx] + math.pi) % (2 * math.pi) - math.pi
            vel = packet[self._vel]
            if abs(err) < p.tolerance_rad and abs(vel) < p.velocity_tolerance:
                break
            u = p.gain * err - p.damping * vel
            u = max(-p.max_command, min(p.max_command, u))
            cmd = list(self._hold)
            cmd[self._cmd] = u
            rt.send(self._dev, tuple(cmd))
            rt.advance(self._rw)
        rt.send(self._dev, tuple(self._hold))
        if abs(err) >= p.tolerance_rad or abs(vel) >= p.velocity_tolerance:
            msg = (f"move_to {p.device} {p.position_deg:g} deg: still {math.degrees(err):.1f} "
                   f"deg away after {p.timeout_s:g} s")
            if p.on_timeout == "fail":
                raise ResetFailed(msg)
            ctx.log.append(msg)


@dataclass(frozen=True)
class WaitCoolParams:
    device: str = param(doc="device to watch")
    below_c: float = param(50.0, gt=0.0, unit="C", doc="wait until the temperature is below")
    field: str = param("temperature_c", doc="temperature field")
    timeout_s: float = param(1800.0, gt=0.0, unit="s", doc="fail the run after this long")
    poll_s: float = param(1.0, gt=0.0, unit="s")


@register("reset", "wait_cool")
class WaitCool(ResetStep):
    """Hold the device safe while it is too hot (the study paused resets above 50 C)."""

    Params = WaitCoolParams

    def __init__(self, params: WaitCoolParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, self._idx = ctx.field(params.device, params.field, f"{path}.field",
                                         f"{path}.device")
        self._safe = ctx.devices[params.device].safe_command()

    def run(self, ctx: ResetContext) -> None:
        p, rt = self.params, ctx.runtime
        temp = rt.buffer(self._dev).latest()[self._idx]
        if temp < p.below_c:
            return
        ctx.log.append(f"{p.device} at {temp:g} C: waiting to cool below {p.below_c:g} C")
        t_end = rt.now() + p.timeout_s
        rt.send(self._dev, self._safe)
        while temp >= p.below_c:
            if rt.now() >= t_end:
                raise ResetFailed(f"{p.device} still at {temp:g} C after {p.timeout_s:g} s")
            rt.advance(p.poll_s)
            rt.send(self._dev, self._safe)
            temp = rt.buffer(self._dev).latest()[self._idx]


@dataclass(frozen=True)
class StopParams:
    device: str = param(doc="device to stop")
    duration_s: float = param(0.0, ge=0.0, le=60.0, unit="s", doc="then hold this long")


@register("reset", "stop")
class Stop(ResetStep):
    """Command the device's safe state and hold it for ``duration_s``."""

    Params = StopParams

    def __init__(self, params: StopParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, dev = ctx.device(params.device, f"{path}.device")
        self._safe = dev.safe_command()
        if params.duration_s and params.duration_s < dev.rw_cycle:
            raise ConfigError(f"{path}.duration_s", f"0 or at least one rw cycle ({dev.rw_cycle})",
                              params.duration_s)

    def run(self, ctx: ResetContext) -> None:
        ctx.runtime.send(self._dev, self._safe)
        if self.params.duration_s:
            ctx.runtime.advance(self.params.duration_s)


@dataclass(frozen=True)
class MoveJointsParams:
    device: str = param(doc="the arm (a device with a joint move, e.g. ur5)")
    q_rad: tuple[float, float, float, float, float, float] = param(
        ge=-2 * math.pi, le=2 * math.pi, unit="rad", doc="joint angles to go to")
    duration_s: float = param(2.0, ge=0.0, le=60.0, unit="s",
                              doc="move time (0: the device's speed and acceleration)")
    tolerance_rad: float = param(0.005, gt=0.0, unit="rad", doc="per joint")
    still_rad_s: float = param(0.01, gt=0.0, unit="rad/s", doc="and every joint slower")
    timeout_s: float = param(10.0, gt=0.0, le=600.0, unit="s")
    on_timeout: Literal["warn", "fail"] = param("fail", doc="warn and go on, or fail the run")


@register("reset", "move_joints")
class MoveJoints(ResetStep):
    """A joint-space move (the UR5's movej over ``duration_s``), then wait until the arm is at
    the goal and still; the command is refreshed every read-write cycle (the device sends the
    move itself once)."""

    Params = MoveJointsParams

    def __init__(self, params: MoveJointsParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._dev, dev = ctx.device(params.device, f"{path}.device")
        if not hasattr(dev, "movej_command") or not hasattr(dev, "inside"):
            raise ConfigError(f"{path}.device", "an arm with joint moves (e.g. ur5)",
                              params.device)
        if not dev.inside(params.q_rad):
            raise ConfigError(f"{path}.q_rad", "a pose inside the device's joint limits and "
                              "box", list(params.q_rad))
        self._q_idx = [dev.field_index(f"q_{j}") for j in range(6)]
        self._qd_idx = [dev.field_index(f"qd_{j}") for j in range(6)]
        self._cmd = dev.movej_command(params.q_rad, params.duration_s)
        self._device = dev
        self._hold = dev.hold_command()
        self._rw = dev.rw_cycle

    def run(self, ctx: ResetContext) -> None:
        p, rt = self.params, ctx.runtime
        t_end = rt.now() + p.timeout_s
        err = math.inf
        while rt.now() < t_end:
            pkt = rt.buffer(self._dev).latest()
            err = max(abs(pkt[i] - g) for i, g in zip(self._q_idx, p.q_rad))
            speed = max(abs(pkt[i]) for i in self._qd_idx)
            if err < p.tolerance_rad and speed < p.still_rad_s:
                break
            rt.send(self._dev, self._cmd)
            rt.advance(self._rw)
        rt.send(self._dev, self._hold)
        if err >= p.tolerance_rad:
            msg = (f"move_joints {p.device}: still {err:.4f} rad from the goal after "
                   f"{p.timeout_s:g} s")
            blocked = getattr(self._device, "motion_blocked", None)
            why = blocked(rt.buffer(self._dev).latest()) if blocked else None
            if why:
                msg += f": {why}"
            if p.on_timeout == "fail":
                raise ResetFailed(msg)
            ctx.log.append(msg)


@dataclass(frozen=True)
class WaitUntilParams:
    device: str = param(doc="device to watch")
    field: str = param(doc="packet field")
    min: float | None = param(None, doc="wait until the field is at least this")
    max: float | None = param(None, doc="wait until the field is at most this")
    timeout_s: float = param(60.0, gt=0.0, le=3600.0, unit="s", doc="then fail the run")


@register("reset", "wait_until")
class WaitUntil(ResetStep):
    """Hold the device safe until a field is within [min, max] (e.g. the UR5's safety mode back
    to normal after a protective stop is unlocked), or fail the run after ``timeout_s``."""

    Params = WaitUntilParams

    def __init__(self, params: WaitUntilParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        if params.min is None and params.max is None:
            raise ConfigError(f"{path}.max", "a bound: 'min' or 'max' (or both)",
                              hint="neither is set")
        self._dev, self._idx = ctx.field(params.device, params.field, f"{path}.field",
                                         f"{path}.device")
        dev = ctx.devices[params.device]
        self._safe, self._rw = dev.safe_command(), dev.rw_cycle

    def _ok(self, v: float) -> bool:
        p = self.params
        return (p.min is None or v >= p.min) and (p.max is None or v <= p.max)

    def run(self, ctx: ResetContext) -> None:
        p, rt = self.params, ctx.runtime
        v = rt.buffer(self._dev).latest()[self._idx]
        if self._ok(v):
            return
        ctx.log.append(f"{p.device}.{p.field} = {v:g}: waiting (up to {p.timeout_s:g} s)")
        t_end = rt.now() + p.timeout_s
        while not self._ok(v):
            if rt.now() >= t_end:
                raise ResetFailed(f"{p.device}.{p.field} still {v:g} after {p.timeout_s:g} s")
            rt.send(self._dev, self._safe)
            rt.advance(max(self._rw, 0.05))
            v = rt.buffer(self._dev).latest()[self._idx]
