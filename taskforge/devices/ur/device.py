"""The ``ur5`` device: a Universal Robots UR5 (CB3) through its real-time interface.

The controller streams its state on port 30003 every 8 ms (CB3; 2 ms on e-Series); each
received message is one read-write cycle: the packet goes to the env's ring, and one program
line goes back (see :mod:`taskforge.devices.ur.commands` for the command tuple).

Packet fields: ``q_0..q_5`` (rad) and ``qd_0..qd_5`` (rad/s) actual, ``qt_0..qt_5`` and
``qdt_0..qdt_5`` the controller's target position and speed, ``flange_x/y/z`` (m, forward
kinematics of the actual joints in the task's ``frame``), ``tool_x/y/z`` (the controller's
TCP position, its base frame; the codec has the whole tool vector), ``safety_mode``,
``robot_mode``, ``speed_scaling``, ``digital_inputs``, ``controller_time`` (s since the
controller started).

Safety filter (every read-write cycle, on both clocks, before a command reaches the arm), with
limits from the task file (``limits``): joint speeds clamped to ``speed_rad_s``; a speedj whose
stopping point would leave the joint limits or the flange box is replaced by zero speeds (the
stopping point is where the arm would come to rest if it braked at ``speedj_accel`` after one
more cycle of the command, both ramped as the controller ramps speeds, from the controller's
own target position and speed, as the study's checks used q target); when the arm is outside,
it is brought back at ``return_speed_rad_s`` along damped-least-squares inverse kinematics
toward the box point nearest the flange (``margin_m`` inside), moving only ``return_joints``,
and joints outside their limits are driven back inside. A movej or servoj whose goal lies
outside is replaced by stopj; a move whose stopping point would leave is stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from taskforge.devices.base import (
    Command,
    Device,
    DeviceParams,
    FieldSpec,
    Packet,
    SimDevice,
    check_fault_specs,
)
from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur import protocol as urp
from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.registry import register

TCP_PREFIX = "tcp://"
Q_REF = (1.587, -2.4, 1.5, -0.718, 1.637, 1.009)  # the study's reference pose, rad
MAX_SPEED = math.pi  # rad/s, the UR5's joint speed limit (180 deg/s)
LAYOUT_SIZES = (1044, 1060, 1108, 1116, 1140, 1220)

_Vec3 = tuple[float, float, float]
_Vec6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class UR5Limits:
    box_low_m: _Vec3 = param((-0.3, -0.6, 0.5), ge=-2.0, le=2.0, unit="m")
    """Lower corner of the flange's box, in the device's ``frame`` (default: the study's
    UR-Reacher-6 box)."""
    box_high_m: _Vec3 = param((0.2, 0.4, 1.0), ge=-2.0, le=2.0, unit="m")
    """Upper corner of the flange's box."""
    joint_low_deg: _Vec6 = param((-360.0,) * 6, ge=-360.0, le=360.0, unit="deg")
    joint_high_deg: _Vec6 = param((360.0,) * 6, ge=-360.0, le=360.0, unit="deg")
    speed_rad_s: float = param(0.5, gt=0.0, le=MAX_SPEED, unit="rad/s")
    """Largest |joint speed| a speedj may command (and the range actions may map to)."""
    return_speed_rad_s: float = param(0.1, gt=0.0, le=MAX_SPEED, unit="rad/s")
    """Fastest joint speed used to bring the arm back inside."""
    return_joints: tuple[int, ...] = param((0, 1, 2, 3, 4, 5), ge=0, le=5)
    """Joints the return toward the box may move (e.g. [1, 2] for UR-Reacher-2's plane)."""
    margin_m: float = param(0.01, ge=0.0, le=0.2, unit="m")
    """The return aims this far inside the box."""


@dataclass(frozen=True)
class UR5ProtectiveStop:
    max_stops: int = param(3, ge=1, le=1000)
    """This many protective stops within ``window_s`` end the run with a DeviceError."""
    window_s: float = param(600.0, gt=0.0, unit="s")
    unlock: bool = param(False)
    """Unlock automatically through the dashboard port (29999). Off by default: a person
    should look at the cause of a protective stop before the arm moves again."""
    unlock_after_s: float = param(5.5, ge=0.0, le=600.0, unit="s")
    """Wait this long after the stop before unlocking (the controller refuses before 5 s)."""


@dataclass(frozen=True)
class UR5Reconnect:
    retries: int = param(3, ge=0, le=100)
    """Reconnection attempts after the stream is lost, before a DeviceError."""
    delay_s: float = param(0.5, ge=0.0, le=60.0, unit="s")


@dataclass(frozen=True)
class UR5SimParams:
    q0_rad: _Vec6 = param(Q_REF, ge=-2 * math.pi, le=2 * math.pi, unit="rad")
    """Initial joint angles of the simulator (default: the study's reference pose)."""
    layout: int = param(1060, doc="controller message size the protocol server streams")
    """1044, 1060 (software 3.2-3.4, the study's), 1108, 1116, 1140 or 1220."""
    unlock_delay_s: float = param(5.0, ge=0.0, le=60.0, unit="s")
    """The simulated controller refuses to unlock a protective stop before this."""
    missing_command_s: float = param(0.1, gt=0.0, le=10.0, unit="s")
    """A moving simulated arm with no fresh speedj for this long protective-stops."""
    stats_file: str | None = param(None)
    """Protocol server only: write its counters and per-slot command counts here (JSON) when
    it stops (the timing benchmark counts commands per 8 ms slot from it)."""
    faults: tuple[str, ...] = param(())
    """Protocol server only (``clock=wall`` with ``transport: sim``): faults to inject, in the
    ``--fault`` grammar of :mod:`taskforge.devices.faults`, e.g. ``[corrupt=0.01@2, silent@5]``."""


@dataclass(frozen=True)
class UR5Params(DeviceParams):
    rw_cycle: float = param(0.008, gt=0.0, le=1.0, unit="s")
    """The controller's stream period: 0.008 (CB3, 125 Hz) or 0.002 (e-Series)."""
    command_timeout: float = param(0.5, gt=0.0, le=60.0, unit="s")
    """A command older than this is replaced by stopj (the study's 0.5 s)."""
    host: str | None = param(None)
    """The controller's address; sets the transport to ``tcp://<host>:<port>``."""
    port: int = param(30003, ge=1, le=65535)
    dashboard_port: int = param(29999, ge=1, le=65535)
    frame: Literal["study", "base"] = param("study")
    """Frame of ``flange_*``, the box and targets: ``base`` (the controller's, standard DH) or
    ``study`` (rotated 180 deg about z: x and y negated, as the study's box is given)."""
    connect_timeout_s: float = param(2.0, gt=0.0, le=60.0, unit="s")
    silence_s: float = param(0.25, gt=0.0, le=10.0, unit="s")
    """No message for this long (about 30 of the CB3's) counts as a lost stream: reconnect."""
    streams: int = param(2, ge=1, le=3)
    """Connections to the real-time port. The stream has no checksum: with 2 (or 3), a message
    is acted on only when the copies of every connection agree on every field read, so a
    corruption on one link is never passed on (3: the same corruption would have to hit three
    links; fewer messages survive a bad link). 1 relies on the consistency checks alone (a
    corrupt message may pass, off by about a milliradian)."""
    speedj_accel: float = param(1.4, gt=0.0, le=40.0, unit="rad/s^2")
    speedj_time_s: float | None = param(None, gt=0.0, le=1.0, unit="s")
    """speedj's t (default: the read-write cycle, as the study)."""
    stopj_accel: float = param(3.0, gt=0.0, le=40.0, unit="rad/s^2")
    movej_accel: float = param(1.4, gt=0.0, le=40.0, unit="rad/s^2")
    movej_speed: float = param(1.05, gt=0.0, le=MAX_SPEED, unit="rad/s")
    limits: UR5Limits = param(default_factory=UR5Limits)
    protective_stop: UR5ProtectiveStop = param(default_factory=UR5ProtectiveStop)
    reconnect: UR5Reconnect = param(default_factory=UR5Reconnect)
    sim: UR5SimParams = param(default_factory=UR5SimParams)


def _joint_fields(prefix: str, unit: str, low: float, high: float, doc: str) -> tuple:
    return tuple(FieldSpec(f"{prefix}_{j}", unit, low, high, f"{doc}, joint {j}")
                 for j in range(6))


_TWO_PI = 2 * math.pi
PACKET_FIELDS = (
    *_joint_fields("q", "rad", -_TWO_PI, _TWO_PI, "q actual"),
    *_joint_fields("qd", "rad/s", -MAX_SPEED, MAX_SPEED, "qd actual"),
    *_joint_fields("qt", "rad", -_TWO_PI, _TWO_PI, "q target"),
    *_joint_fields("qdt", "rad/s", -MAX_SPEED, MAX_SPEED, "qd target"),
    # the UR5's reach: |a2| + |a3| + d4 + d5 + d6 < 1.1 m from the shoulder (plus d1 in z)
    *(FieldSpec(f"flange_{a}", "m", -1.2, 1.2, f"flange {a}, task frame") for a in "xyz"),
    *(FieldSpec(f"tool_{a}", "m", -1.2, 1.2, f"TCP {a} (controller's base frame)")
      for a in "xyz"),
    FieldSpec("safety_mode", "enum", 1.0, 9.0, "1 normal, 2 reduced, 3 protective stop..."),
    FieldSpec("robot_mode", "enum", -1.0, 7.0, "7 running"),
    FieldSpec("speed_scaling", "1", 0.0, 1.0, "the controller's speed slider x reduced mode"),
    FieldSpec("digital_inputs", "bits", 0.0, 2.0**32 - 1, "digital input bitmask"),
    FieldSpec("controller_time", "s", 0.0, 1e9, "time since the controller started"),
)


def flange(q: Sequence[float], frame: str) -> _Vec3:
    """The flange position of joint angles ``q`` in ``frame`` (``study`` or ``base``)."""
    p = kin.flange_position(q)
    return (-p[0], -p[1], p[2]) if frame == "study" else p


def packet(q, qd, qt, qdt, flange_xyz, tool_xyz, safety_mode, robot_mode, speed_scaling,
           digital_inputs, time_s) -> tuple[float, ...]:
    """The packet fields (no timestamp) from the controller's values."""
    return (*q, *qd, *qt, *qdt, *flange_xyz, *tool_xyz, float(safety_mode), float(robot_mode),
            float(speed_scaling), float(digital_inputs), float(time_s))


def packet_from_state(state, frame: str) -> tuple[float, ...]:
    """The packet fields of a decoded real-time message (:class:`protocol.RTState`)."""
    return packet(state.q_actual, state.qd_actual, state.q_target, state.qd_target,
                  flange(state.q_actual, frame), state.tool_vector[:3], state.safety_mode,
                  state.robot_mode, state.speed_scaling, state.digital_inputs, state.time)


@register("device", "ur5")
class UR5(Device):
    """Universal Robots UR5 (CB3), real-time interface, speedj control (the study's UR tasks)."""

    Params = UR5Params
    schedule = "streamed"
    #: the driver's fault-detection counters beyond the standard ones (driver.STAT_KEYS)
    stat_keys = ("inconsistent", "mismatched", "unconfirmed", "misframed", "lost", "late",
                 "stall_stops")
    packet_fields = PACKET_FIELDS
    command_fields = (
        FieldSpec("mode", "enum", 0.0, 3.0, "0 speedj, 1 servoj, 2 movej, 3 stopj"),
        *_joint_fields("qd", "rad/s", -MAX_SPEED, MAX_SPEED, "speedj speed"),
        *_joint_fields("q", "rad", -_TWO_PI, _TWO_PI, "servoj/movej position"),
        FieldSpec("t", "s", 0.0, 60.0, "movej duration (0: by speed and acceleration)"),
    )

    def __init__(self, params: UR5Params, *, name: str):
        super().__init__(params, name=name)
        lim = params.limits
        self._box_lo, self._box_hi = lim.box_low_m, lim.box_high_m
        self._jlo = tuple(math.radians(v) for v in lim.joint_low_deg)
        self._jhi = tuple(math.radians(v) for v in lim.joint_high_deg)
        self._vmax = lim.speed_rad_s
        self._accel = params.speedj_accel
        self._frame = params.frame
        self._rw_s = params.rw_cycle

    # -- configuration ----------------------------------------------------------------------
    @property
    def transport(self) -> str:
        p = self.params
        return f"{TCP_PREFIX}{p.host}:{p.port}" if p.host else str(p.transport)

    def validate(self, path: str) -> None:
        from taskforge.devices.ur.server import DEVICE_FAULTS

        p, lim = self.params, self.params.limits
        check_fault_specs(p.sim.faults, DEVICE_FAULTS, f"{path}.sim.faults", is_sim=self.is_sim)
        if p.host is not None:
            if p.transport != "sim":
                raise ConfigError(f"{path}.host", "either host or transport, not both", p.host)
            if not _valid_host(p.host):
                raise ConfigError(f"{path}.host", "a host name or IP address", p.host)
        elif p.transport != "sim" and parse_tcp(p.transport) is None:
            raise ConfigError(f"{path}.transport", "'sim' or 'tcp://<host>:<port>'", p.transport)
        for k in range(3):
            if not lim.box_low_m[k] < lim.box_high_m[k]:
                raise ConfigError(f"{path}.limits.box_high_m[{k}]",
                                  f"a value above box_low_m[{k}] ({lim.box_low_m[k]:g})",
                                  lim.box_high_m[k])
        for j in range(6):
            if not lim.joint_low_deg[j] < lim.joint_high_deg[j]:
                raise ConfigError(f"{path}.limits.joint_high_deg[{j}]",
                                  f"a value above joint_low_deg[{j}] ({lim.joint_low_deg[j]:g})",
                                  lim.joint_high_deg[j])
        if len(set(lim.return_joints)) != len(lim.return_joints) or not lim.return_joints:
            raise ConfigError(f"{path}.limits.return_joints", "distinct joint indices 0..5",
                              list(lim.return_joints))
        if p.sim.layout not in LAYOUT_SIZES:
            raise ConfigError(f"{path}.sim.layout", f"one of {list(LAYOUT_SIZES)}", p.sim.layout)
        if min(abs(p.rw_cycle - 0.008), abs(p.rw_cycle - 0.002)) > 1e-9:
            raise ConfigError(f"{path}.rw_cycle", "the controller's stream period: 0.008 (CB3) "
                              "or 0.002 (e-Series)", p.rw_cycle)
        self._check_sim_start(path)

    def _check_sim_start(self, path: str) -> None:
        q0 = self.params.sim.q0_rad
        if not self.joints_inside(q0):
            raise ConfigError(f"{path}.sim.q0_rad", "a start pose inside the joint limits",
                              list(q0))

    def field_limit(self, name: str) -> tuple[float, float]:
        if name.startswith(("q_", "qt_")):
            j = int(name[-1])
            return self._jlo[j], self._jhi[j]
        if name.startswith("flange_"):
            k = "xyz".index(name[-1])
            return self._box_lo[k], self._box_hi[k]
        return super().field_limit(name)

    def command_limit(self, name: str) -> tuple[float, float] | None:
        if name.startswith("qd_"):
            return (-self._vmax, self._vmax)
        if name.startswith("q_"):
            j = int(name[-1])
            return self._jlo[j], self._jhi[j]
        return None

    def safe_command(self) -> Command:
        return uc.STOP

    def hold_command(self) -> Command:
        return uc.HOLD

    def script_settings(self) -> uc.ScriptSettings:
        p = self.params
        return uc.ScriptSettings(
            speedj_accel=p.speedj_accel, speedj_time=p.speedj_time_s or p.rw_cycle,
            stopj_accel=p.stopj_accel, movej_accel=p.movej_accel, movej_speed=p.movej_speed,
            servoj_time=p.rw_cycle,
        )

    def movej_command(self, q: Sequence[float], t: float = 0.0) -> Command:
        return uc.movej_command(q, t)

    def motion_blocked(self, packet: Packet | None) -> str | None:
        """Why the arm does not move in ``packet``'s state (a safety stop), or None."""
        if packet is None:
            return None
        mode = int(packet[self.field_index("safety_mode")])
        if mode in (urp.SAFETY_NORMAL, urp.SAFETY_REDUCED):
            return None
        return f"the controller is in safety mode {mode} ({urp.SAFETY_MODES.get(mode, '?')})"

    def policy(self) -> uc.ProtectiveStopPolicy:
        ps = self.params.protective_stop
        return uc.ProtectiveStopPolicy(ps.max_stops, ps.window_s, ps.unlock, ps.unlock_after_s)

    # -- geometry -----------------------------------------------------------------------------
    def flange(self, q: Sequence[float]) -> _Vec3:
        return flange(q, self._frame)

    def joints_inside(self, q: Sequence[float]) -> bool:
        # plain loops, not all(genexpr): this is the filter's hot path
        for lo, x, hi in zip(self._jlo, q, self._jhi):  # noqa: SIM110
            if not lo <= x <= hi:
                return False
        return True

    def box_inside(self, x: Sequence[float], margin: float = 0.0) -> bool:
        for lo, v, hi in zip(self._box_lo, x, self._box_hi):
            if not lo + margin <= v <= hi - margin:
                return False
        return True

    def inside(self, q: Sequence[float]) -> bool:
        return self.joints_inside(q) and self.box_inside(self.flange(q))

    # -- safety filter ------------------------------------------------------------------------
    def filter(self, command: Command, packet: Packet | None) -> Command:
        if not math.isfinite(sum(command)):  # NaN or inf (or absurdly large) never reaches it
            return uc.STOP
        mode = command[0]
        if mode == uc.STOPJ or packet is None:
            return uc.STOP
        q, v = packet[13:19], packet[19:25]  # the controller's target position and speed
        # inside now: the target joints, and the flange of the actual joints (in the packet)
        inside = self.joints_inside(q) and self.box_inside(packet[25:28])
        if mode == uc.SPEEDJ:
            vmax = self._vmax
            qd = command[1:7]
            clamped = max(qd) > vmax or min(qd) < -vmax
            if clamped:
                qd = [vmax if c > vmax else (-vmax if c < -vmax else c) for c in qd]
            if not inside:
                return uc.speedj_command(self._return_speeds(q))
            if self._speedj_stops_inside(q, v, qd):  # rebuilt: the unused fields are zeros
                return uc.speedj_command(qd)
            return uc.HOLD
        if mode not in (uc.MOVEJ, uc.SERVOJ) or not 0.0 <= command[uc.T] <= 60.0:
            return uc.STOP  # an unknown mode, or a duration the controller would refuse
        goal = command[7:13]
        if not self.inside(goal):
            return uc.STOP
        if not inside:  # come back first; the move goes on from inside
            return uc.speedj_command(self._return_speeds(q))
        if mode == uc.SERVOJ:
            return self._guard_servo(q, v, goal)
        v1 = self._move_speed(q, v, goal, command[uc.T])
        if self._stop_inside(q, v, v1, self.params.stopj_accel):
            return uc.movej_command(goal, command[uc.T])
        return uc.STOP

    def _move_speed(self, q, v, goal, t: float) -> list[float]:
        """A bound on a movej's speeds one cycle later: accelerating toward the goal at the
        move's acceleration (a timed move may need more: ``4 D / t^2`` over the distance left)."""
        d = [g - x for g, x in zip(goal, q)]
        dist = max(map(abs, d))
        if dist == 0.0:
            return list(v)
        accel = self.params.movej_accel
        if t > 0.0:
            accel = max(accel, 4.0 * dist / (t * t))
        k = accel * self._rw_s / dist
        return [w + dj * k for w, dj in zip(v, d)]

    def _guard_servo(self, q, v, goal) -> Command:
        """A servoj reaches its goal within one cycle: limit that step to ``speed_rad_s``, and
        stop instead if the arm could not stop inside from the speed it implies."""
        rw = self._rw_s
        speed = [(g - x) / rw for g, x in zip(goal, q)]
        peak = max(map(abs, speed))
        if peak > self._vmax:
            k = self._vmax / peak
            speed = [w * k for w in speed]
            goal = [x + w * rw for x, w in zip(q, speed)]
        if not self._stop_inside(q, v, speed, self.params.stopj_accel):
            return uc.STOP
        return uc.servoj_command(goal)

    def _speedj_stops_inside(self, q, v, qd) -> bool:
        """``_stop_inside(q, v, _next_speed(v, qd))`` fused into one pass: the filter's hot
        path runs every 8 ms cycle, and the in-process simulator many times faster (the two
        are tested equal). Both check the stopping point and the end of the coming cycle."""
        step = self._accel * self._rw_s
        m = 0.0
        for c, w in zip(qd, v):
            d = c - w
            if d > m:
                m = d
            elif -d > m:
                m = -d
        k1 = 1.0 if m <= step else step / m
        v1 = [w + (c - w) * k1 for c, w in zip(qd, v)]
        lead = 0.0
        for w1 in v1:
            if w1 > lead:
                lead = w1
            elif -w1 > lead:
                lead = -w1
        k = lead / (2.0 * self._accel)
        h = 0.5 * self._rw_s
        rest, end = [], []
        reverses = False
        for qj, w, w1, lo, hi in zip(q, v, v1, self._jlo, self._jhi):
            e = qj + (w + w1) * h
            x = e + w1 * k
            if not lo <= x <= hi:
                return False
            if w * w1 < 0.0:
                reverses = True
            rest.append(x)
            end.append(e)
        if reverses and not self._turns_inside(q, v, v1, self._rw_s):
            return False
        return self._path_inside(q, v, v1, end, rest)

    def _turns_inside(self, q, v, v1, rw: float) -> bool:
        """A joint that reverses within the cycle: its turning point must be inside too."""
        for j, (w, w1) in enumerate(zip(v, v1)):
            if w * w1 < 0.0:
                turn = q[j] + w * abs(w) * rw / (2.0 * abs(w1 - w))
                if not self._jlo[j] <= turn <= self._jhi[j]:
                    return False
        return True

    def _next_speed(self, v, qd: Sequence[float]) -> Sequence[float]:
        """Joint speeds one cycle later under speedj(qd) with the leading-axis acceleration."""
        m = max([abs(c - w) for c, w in zip(qd, v)])
        step = self._accel * self._rw_s
        if m <= step:
            return qd
        k = step / m
        return [w + (c - w) * k for c, w in zip(qd, v)]

    def _stop_inside(self, q, v, v1=None, accel: float | None = None) -> bool:
        """Does the arm come to rest inside if the command takes its speeds from ``v`` to
        ``v1`` over the next cycle (the speed ramps linearly: it travels ``(v + v1) / 2`` per
        second) and it then brakes from ``v1`` (leading axis at ``speedj_accel``, every joint
        stopping together: joint j travels ``v1_j * T / 2``, ``T = max|v1| / accel``)?
        ``v1`` None: braking starts now, from ``v``. ``accel``: the braking deceleration (default
        ``speedj_accel``: zero speeds; moves are stopped with stopj at ``stopj_accel``)."""
        rw = self._rw_s
        if v1 is None:
            v1, rw = v, 0.0
        lead = max(max(v1), -min(v1))
        k = lead / (2.0 * (accel or self._accel))
        h = 0.5 * rw
        end = [qj + (w + w1) * h for qj, w, w1 in zip(q, v, v1)]
        rest = [e + w1 * k for e, w1 in zip(end, v1)]
        if not self.joints_inside(rest):
            return False
        if not (self._path_inside(q, v, v1, end, rest) if rw else
                self.box_inside(self.flange(rest))):
            return False
        return self._turns_inside(q, v, v1, rw)

    #: fractions of the braking travel where the flange is checked between the cycle's end and
    #: the stopping point (with the speed falling linearly, after 1/4 and 1/2 of the braking time)
    _BRAKE_SAMPLES = (0.4375, 0.75)

    def _path_inside(self, q, v, v1, end, rest) -> bool:
        """The flange inside the box along the joint path: halfway through the coming cycle, at
        its end, on the way to the stopping point, and there. The joints move in straight lines
        but the flange does not (a base rotation sweeps a circle): checking the ends only let
        a sweep past a wall dip through it (found by bench/envelope.py and a review)."""
        box, flange = self.box_inside, self.flange
        mid = [qj + 0.5 * self._rw_s * (0.75 * w + 0.25 * w1) for qj, w, w1 in zip(q, v, v1)]
        if not (box(flange(rest)) and box(flange(end)) and box(flange(mid))):
            return False
        return all(box(flange([e + f * (x - e) for e, x in zip(end, rest)]))
                   for f in self._BRAKE_SAMPLES)

    def _return_speeds(self, q) -> list[float]:
        """Slow joint speeds that bring the arm back inside the joint limits and the box."""
        lim = self.params.limits
        x = self.flange(q)
        lo, hi, m = self._box_lo, self._box_hi, lim.margin_m
        goal = [min(max(x[k], lo[k] + m), hi[k] - m) for k in range(3)]
        dq = np.zeros(6)
        if not self.box_inside(x):
            base = (-goal[0], -goal[1], goal[2]) if self._frame == "study" else tuple(goal)
            dq = np.asarray(kin.dls_step(q, base, lim.return_joints, 0.05), dtype=float)
        for j in range(6):
            if q[j] < self._jlo[j]:
                dq[j] = self._jlo[j] - q[j] + 0.01
            elif q[j] > self._jhi[j]:
                dq[j] = self._jhi[j] - q[j] - 0.01
        qd = dq / 0.5  # reach the goal in about half a second...
        peak = float(np.max(np.abs(qd)))
        if peak > lim.return_speed_rad_s:  # ...but never faster than the return speed
            qd *= lim.return_speed_rad_s / peak
        return [float(w) for w in qd]

    # -- reaching it --------------------------------------------------------------------------
    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        return UR5Sim(self)

    def make_driver(self):
        from taskforge.devices.ur.driver import UR5Driver

        p = self.params
        host, port = parse_tcp(self.transport) or ("", 0)
        return UR5Driver(
            host, port, p.dashboard_port, settings=self.script_settings(), policy=self.policy(),
            frame=p.frame, connect_timeout_s=p.connect_timeout_s, silence_s=p.silence_s,
            retries=p.reconnect.retries, retry_delay_s=p.reconnect.delay_s, streams=p.streams,
        )  # fmt: skip

    @contextlib.contextmanager
    def serve(self) -> Iterator[UR5]:
        """Start the TCP protocol server on 127.0.0.1; yield this device reached through it."""
        from taskforge.devices.ur.server import serve_subprocess

        s = self.params.sim
        args = ["--layout", str(s.layout), "--period", repr(self.rw_cycle),
                "--unlock-delay", repr(s.unlock_delay_s),
                "--missing-command", repr(s.missing_command_s),
                "--q0", ",".join(repr(v) for v in s.q0_rad)]
        if s.stats_file:
            args += ["--stats", s.stats_file]
        for spec in s.faults:
            args += ["--fault", spec]
        with serve_subprocess(args) as (ports, _proc):
            params = dataclasses.replace(self.params, transport="sim", host="127.0.0.1",
                                         port=ports[0], dashboard_port=ports[1])
            yield UR5(params, name=self.name)

    def describe(self) -> str:
        p, lim = self.params, self.params.limits
        ps = p.protective_stop
        return (f"{self.name}: ur5 on {self.transport} (dashboard port {p.dashboard_port}), "
                f"stream {self.rw_cycle * 1000:g} ms, stopj after {p.command_timeout:g} s "
                f"without a command; frame {p.frame}; limits: |qd| <= {lim.speed_rad_s:g} rad/s,"
                f" box {list(lim.box_low_m)}..{list(lim.box_high_m)} m, joints "
                f"{list(lim.joint_low_deg)}..{list(lim.joint_high_deg)} deg, return at "
                f"{lim.return_speed_rad_s:g} rad/s with joints {list(lim.return_joints)}; "
                f"protective stops: end after {ps.max_stops} in {ps.window_s:g} s, unlock "
                f"{'automatically' if ps.unlock else 'by hand'}")


def _valid_host(host: str) -> bool:
    """An IP address (v4 or v6, brackets allowed) or a DNS name."""
    import ipaddress

    try:
        ipaddress.ip_address(host.strip("[]"))
        return True
    except ValueError:
        pass
    labels = host.rstrip(".").split(".")
    return bool(host) and all(lab and len(lab) <= 63 and lab.replace("-", "").isalnum()
                              and not lab.startswith("-") for lab in labels)


def parse_tcp(transport: str) -> tuple[str, int] | None:
    """``tcp://host:port`` -> (host, port), or None when it is not one."""
    if not transport.startswith(TCP_PREFIX):
        return None
    host, sep, port = transport[len(TCP_PREFIX):].rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host.strip("[]"), int(port)


class UR5Sim(SimDevice):
    """In-process UR5: the controller model, fed the program lines the driver would send."""

    def __init__(self, device: UR5):
        from taskforge.devices.ur.model import UR5Model, UR5ModelParams

        p = device.params
        mp = UR5ModelParams(unlock_delay_s=p.sim.unlock_delay_s,
                            missing_command_s=p.sim.missing_command_s)
        self.model = UR5Model(mp, p.sim.q0_rad)
        self.writer = uc.ScriptWriter(device.script_settings())
        self.monitor = uc.SafetyMonitor(device.policy(), "sim")
        self._frame = p.frame

    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        m = self.model
        script = self.writer.script(command)
        if script is not None:
            m.execute(script)
        m.step(dt)
        if self.monitor.update(m.safety_mode, m.time) and m.unlock():
            self.writer.forget()
        return self.sense()

    def sense(self) -> tuple[float, ...]:
        m = self.model
        q, qd = m.q, m.qd  # the model's actual joints equal its target (no tracking lag)
        tool = kin.flange_position(q)
        here = (-tool[0], -tool[1], tool[2]) if self._frame == "study" else tool
        return (*q, *qd, *q, *qd, *here, *tool, float(m.safety_mode), float(m.robot_mode), 1.0,
                0.0, m.time)
