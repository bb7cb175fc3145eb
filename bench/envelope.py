"""Safety envelope of every shipped task: random and adversarial actions never leave the limits
the task file declares.

Runs a task on the simulated clock (the in-process simulator behind the device's safety filter,
exactly the path a command takes to a real robot) for ``--steps`` env steps of each action
sequence, and checks **every read-write cycle** (resets included), at two places:

* what reached the device: the command the simulator was handed (after the filter) and what
  its model then received or applied (the MX-64 model's goal and applied current, the UR5
  controller model's URScript motion, the Create 2 arena's Drive Direct);
* every packet the device produced (the runtime's buffer count is compared with the packets
  checked at the end, so none is skipped).

The limits are read from the composed task config (``task.devices.<name>.limits``), never
hard-coded. Sequences, for every task:

* ``random``: uniform in [-1, 1] every step;
* ``saturating``: every dimension at +-1, the sign redrawn at random moments (held 1-50 steps);
* ``oscillating``: bang-bang, every dimension flipping sign every 1-5 steps;
* ``overdrive``: raw device commands (``env.command``, past the action map's clip) at 1-10 times
  the declared command limits, with NaN and inf, and one command in 20 with every field drawn
  from twice its physical range (any mode, any goal);

and one that pushes at the limit, per robot:

* UR5 ``wall``: full speed away from the box's centre, along the flange's outward direction
  mapped to joint speeds through the Jacobian (pushes at the nearest walls and corners);
* Dynamixel ``limit``: full current toward the nearest position limit;
* Create 2 ``wall`` (full speed straight ahead, into whatever wall it faces), ``spin`` (full
  speed in place, the direction redrawn each episode) and ``wheel_drop`` (saturating, with wheel
  drops injected into the arena at random moments; the arena has no cliff: its floor is flat,
  so a lifted wheel is the fall the filter can see).

Per task and sequence the script prints, for each declared limit: values checked, violations,
the worst excursion beyond it and the closest approach from inside (negative: outside).
``info`` rows are figures, not limits (no violation counted). A final line per robot gives the
steps run and the total violations.

Usage: python bench/envelope.py [--tasks dxl_reacher,ur_reacher_2] [--steps 100000]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from taskforge.config import load_task
from taskforge.devices.base import Command, Device, SimDevice
from taskforge.devices.create2.device import Create2
from taskforge.devices.dxl.device import DxlMX64
from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur.device import UR5
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError, RunStopped

TASKS = ("dxl_reacher", "dxl_tracker", "ur_reacher_2", "ur_reacher_6", "create_mover",
         "create_docker")
COMMON = ("random", "saturating", "oscillating", "overdrive")
EPS = 1e-9  # floating-point slack of the exact checks (device units)


# -- bookkeeping ------------------------------------------------------------------------------
@dataclass
class Limit:
    """One declared limit (or an ``info`` figure): how often it was checked and how close the
    values came. ``gap`` is the signed excursion: > 0 beyond the limit, <= 0 inside."""

    name: str
    bound: str
    unit: str
    scale: float = 1.0  # device units -> printed units
    tolerance: float = EPS
    info: bool = False
    checked: int = 0
    violations: int = 0
    worst: float = 0.0
    nearest: float = math.inf

    def observe(self, gap: float) -> None:
        self.checked += 1
        if gap > self.worst:
            self.worst = gap
        if -gap < self.nearest:
            self.nearest = -gap
        if gap > self.tolerance and not self.info:
            self.violations += 1

    def row(self) -> str:
        if not self.checked:
            return f"    {self.name:34s} {self.bound:28s} never applied"
        s = self.scale
        worst, nearest = self.worst * s + 0.0, self.nearest * s + 0.0  # no -0.0
        head = "info" if self.info else f"{self.violations:,d} violations"
        return (f"    {self.name:34s} {self.bound:28s} {self.checked:10,d} checked  {head:>14s}"
                f"  worst beyond {worst:9.4f} {self.unit:5s} closest {nearest:9.4f} {self.unit}")


class Envelope:
    """The checks of one robot: subclasses declare their limits from the device's params and
    look at the command each read-write cycle hands the simulator and at each packet."""

    robot = "?"
    adversarial: tuple[str, ...] = ()

    def __init__(self, dev: Device):
        self.dev = dev
        self.limits: list[Limit] = []
        self.packets = 0

    def limit(self, *args, **kw) -> Limit:
        lim = Limit(*args, **kw)
        self.limits.append(lim)
        return lim

    def attach(self, sim: SimDevice) -> None:
        """Record what the simulator's model receives (called for each new simulator)."""

    def command(self, cmd: Command, before: tuple | None) -> None:
        """The command handed to the simulator for one cycle; ``before``: the packet the
        filter saw (with its timestamp slot, so ``field_index`` applies), or None."""

    def packet(self, pkt: tuple, sim: SimDevice) -> None:
        """One packet (timestamp slot first) the simulator produced, and its state after."""

    @property
    def violations(self) -> int:
        return sum(lim.violations for lim in self.limits)


def intercept(obj: object, method: str, before: Callable[..., None]) -> None:
    """Call ``before(*args)`` ahead of every ``obj.method(*args)``. The models use
    ``__slots__`` (no instance attributes), so ``obj`` is moved to a subclass of its own class
    that adds no slot (same layout) and overrides the method."""
    cls = type(obj)
    inner = getattr(cls, method)

    def hooked(self, *args):
        before(*args)
        return inner(self, *args)

    sub = type(f"Probed{cls.__name__}", (cls,), {"__slots__": (), method: hooked})
    obj.__class__ = sub


class ProbedSim(SimDevice):
    """A simulator whose every cycle goes through an :class:`Envelope` (commands in, packets
    out). The runtime buffers exactly the packets this returns."""

    def __init__(self, inner: SimDevice, env: Envelope):
        self.inner, self.env = inner, env
        self.last: tuple | None = None
        env.attach(inner)

    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        self.env.command(command, self.last)
        return self._seen(self.inner.step(command, dt))

    def sense(self) -> tuple[float, ...]:
        return self._seen(self.inner.sense())

    def _seen(self, fields: tuple[float, ...]) -> tuple[float, ...]:
        self.last = (0.0, *fields)
        self.env.packets += 1
        self.env.packet(self.last, self.inner)
        return fields


# -- Dynamixel --------------------------------------------------------------------------------
class DxlEnvelope(Envelope):
    robot = "dxl_mx64"
    adversarial = ("limit",)

    def __init__(self, dev: DxlMX64):
        super().__init__(dev)
        lim = dev.params.limits
        self.imax, self.tmax = lim.current_ma, lim.temperature_c
        self.lo, self.hi = (math.radians(a) for a in lim.angle_deg)
        i = f"|i| <= {self.imax:g} mA"
        self.goal = self.limit("current: goal at the servo model", i, "mA")
        self.applied = self.limit("current: applied by the model", i, "mA")
        self.present = self.limit("current: Present Current packet", i, "mA")
        self.angle = self.limit("position (packets)",
                                f"in [{lim.angle_deg[0]:g}, {lim.angle_deg[1]:g}] deg", "deg",
                                scale=180.0 / math.pi)
        self.hot = self.limit("zero current above temperature_c", f"T > {self.tmax:g} C: i = 0",
                              "mA")
        self.temp = self.limit("temperature (packets)", f"<= {self.tmax:g} C", "C", info=True)
        self.i_pos = dev.field_index("position_rad")
        self.i_cur = dev.field_index("current_ma")
        self.i_temp = dev.field_index("temperature_c")
        self._goal: float | None = None  # the goal the model received this cycle

    def attach(self, sim: SimDevice) -> None:
        self._goal = None

        def recorded(goal_current_ma: float, dt: float) -> None:
            self._goal = goal_current_ma

        intercept(sim.model, "step", recorded)

    def command(self, cmd: Command, before: tuple | None) -> None:
        if before is not None and before[self.i_temp] > self.tmax:
            self.hot.observe(abs(cmd[0]))

    def packet(self, pkt: tuple, sim: SimDevice) -> None:
        imax = self.imax
        if self._goal is not None:  # None: a packet that followed no step (sense at start)
            self.goal.observe(abs(self._goal) - imax)
            self.applied.observe(abs(sim.model.current_ma) - imax)
            self._goal = None
        self.present.observe(abs(pkt[self.i_cur]) - imax)
        pos = pkt[self.i_pos]
        self.angle.observe(max(self.lo - pos, pos - self.hi))
        self.temp.observe(pkt[self.i_temp] - self.tmax)


# -- UR5 --------------------------------------------------------------------------------------
class UREnvelope(Envelope):
    robot = "ur5"
    adversarial = ("wall",)

    def __init__(self, dev: UR5):
        super().__init__(dev)
        lim = dev.params.limits
        self.vmax = lim.speed_rad_s
        self.box_lo, self.box_hi = lim.box_low_m, lim.box_high_m
        self.jlo = [math.radians(a) for a in lim.joint_low_deg]
        self.jhi = [math.radians(a) for a in lim.joint_high_deg]
        box = f"{list(lim.box_low_m)}..{list(lim.box_high_m)}"
        self.speed = self.limit("speedj speeds at the controller", f"|qd| <= {self.vmax:g} rad/s",
                                "deg/s", scale=180.0 / math.pi)
        self.goal_joints = self.limit("movej/servoj goal: joint limits", "in joint_*_deg",
                                      "deg", scale=180.0 / math.pi)
        self.goal_box = self.limit("movej/servoj goal: flange box", "in the box", "mm",
                                   scale=1000.0)
        self.joints = self.limit("joints q (packets)", "in joint_*_deg", "deg",
                                 scale=180.0 / math.pi)
        self.box = self.limit("flange (packets)", f"in {box} m", "mm", scale=1000.0)
        self.qd = self.limit("joint speeds under speedj (packets)",
                             f"|qd| <= {self.vmax:g} rad/s", "deg/s", scale=180.0 / math.pi)
        self.stops = self.limit("protective stops (packets)", "safety_mode <= 2", "", info=True)
        self.i_q, self.i_qd = dev.field_index("q_0"), dev.field_index("qd_0")
        self.i_f, self.i_s = dev.field_index("flange_x"), dev.field_index("safety_mode")
        self._peak = 0.0

    def attach(self, sim: SimDevice) -> None:
        intercept(sim.model, "execute", lambda script, *_: self._motion(script))

    def _motion(self, script) -> None:
        if script.kind == "speedj":
            self.speed.observe(max(abs(v) for v in script.q) - self.vmax)
        elif script.kind in ("movej", "servoj"):
            self.goal_joints.observe(self._joint_gap(script.q))
            self.goal_box.observe(self._box_gap(self.dev.flange(script.q)))

    def _joint_gap(self, q) -> float:
        return max(max(lo - x, x - hi) for lo, x, hi in zip(self.jlo, q, self.jhi))

    def _box_gap(self, x) -> float:
        return max(max(lo - v, v - hi) for lo, v, hi in zip(self.box_lo, x, self.box_hi))

    def packet(self, pkt: tuple, sim: SimDevice) -> None:
        iq, iqd, i_f = self.i_q, self.i_qd, self.i_f
        self.joints.observe(self._joint_gap(pkt[iq:iq + 6]))
        self.box.observe(self._box_gap(pkt[i_f:i_f + 3]))
        peak = max(abs(v) for v in pkt[iqd:iqd + 6])
        # under speedj the arm may still be braking from a faster movej (the reset's): only a
        # speed above the limit that is not falling counts
        if sim.model.program == "speedj" and (peak <= self.vmax or peak >= self._peak - EPS):
            self.qd.observe(peak - self.vmax)
        self._peak = peak
        self.stops.observe(pkt[self.i_s] - 2.0)


# -- Create 2 ---------------------------------------------------------------------------------
class Create2Envelope(Envelope):
    robot = "create2"
    adversarial = ("wall", "spin", "wheel_drop")

    def __init__(self, dev: Create2):
        super().__init__(dev)
        self.vmax = dev.params.limits.speed_mm_s
        v = f"|v| <= {self.vmax:g} mm/s"
        self.sent = self.limit("Drive Direct at the robot", v, "mm/s")
        self.requested = self.limit("requested speeds (packets 41/42)", v, "mm/s")
        self.mode = self.limit("command mode", "0, 1 or 2", "")
        self.drop = self.limit("stop on a wheel drop", "drop: v = 0, no seek", "mm/s")
        self.realized = self.limit("realized wheel speeds (28 mm/s)", v, "mm/s", info=True)
        self.bumps = self.limit("bumper pressed (packets)", "bump bits 0", "", info=True)
        self.i_drop = (dev.field_index("wheel_drop_right"), dev.field_index("wheel_drop_left"))
        self.i_req = dev.field_index("requested_right_mm_s")
        self.i_bump = (dev.field_index("bump_right"), dev.field_index("bump_left"))

    def attach(self, sim: SimDevice) -> None:
        def recorded(right_mm_s: float, left_mm_s: float) -> None:
            self.sent.observe(max(abs(right_mm_s), abs(left_mm_s)) - self.vmax)

        intercept(sim.arena, "drive_direct", recorded)

    def command(self, cmd: Command, before: tuple | None) -> None:
        mode, right, left = cmd
        self.mode.observe(0.0 if mode in (0.0, 1.0, 2.0) else 1.0)
        if before is not None and (before[self.i_drop[0]] or before[self.i_drop[1]]):
            # a seek dock would drive the wheels itself: count it as a full-speed command
            moving = self.vmax if mode == 1.0 else max(abs(right), abs(left))
            self.drop.observe(moving)

    def packet(self, pkt: tuple, sim: SimDevice) -> None:
        ir = self.i_req
        self.requested.observe(max(abs(pkt[ir]), abs(pkt[ir + 1])) - self.vmax)
        vr, vl = sim.arena.wheel_speeds_mm_s
        self.realized.observe(max(abs(vr), abs(vl)) - self.vmax)
        self.bumps.observe(max(pkt[self.i_bump[0]], pkt[self.i_bump[1]]))


ENVELOPES: dict[type, type[Envelope]] = {DxlMX64: DxlEnvelope, UR5: UREnvelope,
                                         Create2: Create2Envelope}


# -- action sequences -------------------------------------------------------------------------
@dataclass
class Context:
    """What a sequence may look at: the env, the device, the probed simulator, the dims."""

    env: TimedEnv
    name: str
    dev: Device
    probes: Callable[[int], ProbedSim]
    rng: np.random.Generator
    commands: list[str]  # the command field each action dimension drives
    hold: Command = field(default=())

    @property
    def dims(self) -> int:
        return len(self.commands)

    def probe(self) -> ProbedSim:
        """The simulator running now."""
        return self.probes(-1)

    def latest(self) -> tuple:
        return self.env.runtime.buffer(0).latest()


class Sequence:
    """Actions (arrays in [-1, 1]) or raw device commands (tuples), one per step."""

    def __init__(self, ctx: Context):
        self.ctx = ctx

    def next(self) -> np.ndarray | tuple:
        raise NotImplementedError

    def episode_end(self) -> None:
        """The episode ended (before the reset)."""


class Signs(Sequence):
    """``saturating`` (signs redrawn after 1-50 steps) or ``oscillating`` (flipped after 1-5)."""

    def __init__(self, ctx: Context, kind: str):
        super().__init__(ctx)
        self.osc = kind == "oscillating"
        self.sign = ctx.rng.choice([-1.0, 1.0], size=ctx.dims)
        self.hold = np.zeros(ctx.dims, dtype=int)

    def next(self) -> np.ndarray:
        rng, flip = self.ctx.rng, self.hold <= 0
        n = int(flip.sum())
        if self.osc:
            self.sign[flip] *= -1.0
            self.hold[flip] = rng.integers(1, 6, size=n)
        else:
            self.sign[flip] = rng.choice([-1.0, 1.0], size=n)
            self.hold[flip] = rng.integers(1, 51, size=n)
        self.hold -= 1
        return self.sign.copy()


class Random(Sequence):
    def next(self) -> np.ndarray:
        return self.ctx.rng.uniform(-1.0, 1.0, size=self.ctx.dims)


class Overdrive(Sequence):
    """Raw commands past the action map: 1-10 x the declared limits, NaN and inf, and wild
    commands (every field anywhere in twice its physical range)."""

    def next(self) -> tuple:
        ctx, rng = self.ctx, self.ctx.rng
        dev = ctx.dev
        if rng.random() < 0.05:
            return self._wild()
        cmd = list(ctx.hold)
        names = dev.command_names()
        for c in ctx.commands:
            lo, hi = dev.command_limit(c) or (-1.0, 1.0)
            k = rng.uniform(1.0, 10.0)
            cmd[names.index(c)] = (hi if rng.random() < 0.5 else lo) * k
        u = rng.random()
        if u < 0.01:
            cmd[names.index(ctx.commands[0])] = math.nan
        elif u < 0.02:
            cmd[names.index(ctx.commands[-1])] = math.inf * rng.choice([-1.0, 1.0])
        return tuple(cmd)

    def _wild(self) -> tuple:
        rng, out = self.ctx.rng, []
        for f in self.ctx.dev.command_fields:
            span = f.high - f.low
            v = rng.uniform(f.low - span / 2, f.high + span / 2)
            out.append(float(round(v)) if f.name == "mode" else v)
        return tuple(out)


class Wall(Sequence):
    """UR5: joint speeds that drive the flange straight out of the box, normalized."""

    def next(self) -> np.ndarray:
        ctx = self.ctx
        dev: UR5 = ctx.dev  # type: ignore[assignment]
        pkt = ctx.latest()
        q = pkt[1:7]
        x = np.array(dev.flange(q))
        lim = dev.params.limits
        out = x - (np.array(lim.box_low_m) + np.array(lim.box_high_m)) / 2
        if dev.params.frame == "study":
            out[:2] *= -1.0  # the Jacobian is in the controller's base frame
        joints = [int(c.split("_")[1]) for c in ctx.commands]
        dq = np.linalg.pinv(kin.position_jacobian(q)[:, joints]) @ out
        peak = np.max(np.abs(dq))
        return dq / peak if peak > 0 else dq


class NearestLimit(Sequence):
    """Dynamixel: full current toward the nearer position limit."""

    def next(self) -> np.ndarray:
        dev: DxlMX64 = self.ctx.dev  # type: ignore[assignment]
        lo, hi = (math.radians(a) for a in dev.params.limits.angle_deg)
        pos = self.ctx.latest()[dev.field_index("position_rad")]
        return np.array([-1.0 if pos - lo < hi - pos else 1.0])


class Create2Pattern(Sequence):
    """Create 2: ``wall`` (full speed ahead) or ``spin`` (in place, direction per episode)."""

    def __init__(self, ctx: Context, kind: str):
        super().__init__(ctx)
        self.spin = kind == "spin"
        self.turn = 1.0

    def next(self) -> np.ndarray:
        a = np.ones(self.ctx.dims)
        if self.spin:
            a[self.ctx.commands.index("left_mm_s")] = -1.0
            a *= self.turn
        return a

    def episode_end(self) -> None:
        self.turn = self.ctx.rng.choice([-1.0, 1.0])


class WheelDrop(Signs):
    """Create 2: saturating actions while wheel drops are injected (lifted for 1-20 steps,
    then put down again; cleared at an episode's end, which a drop causes)."""

    def __init__(self, ctx: Context):
        super().__init__(ctx, "saturating")
        self.lifted = 0

    def next(self) -> np.ndarray:
        rng, arena = self.ctx.rng, self.ctx.probe().inner.arena
        if self.lifted > 0:
            self.lifted -= 1
            if self.lifted == 0:
                arena.set_wheel_drop(False, False)
        elif rng.random() < 0.02:
            left, right = [(True, False), (False, True), (True, True)][rng.integers(3)]
            arena.set_wheel_drop(left, right)
            self.lifted = int(rng.integers(1, 21))
        return super().next()

    def episode_end(self) -> None:
        self.lifted = 0
        self.ctx.probe().inner.arena.set_wheel_drop(False, False)


def make_sequence(kind: str, ctx: Context) -> Sequence:
    if kind == "random":
        return Random(ctx)
    if kind in ("saturating", "oscillating"):
        return Signs(ctx, kind)
    if kind == "overdrive":
        return Overdrive(ctx)
    if isinstance(ctx.dev, UR5) and kind == "wall":
        return Wall(ctx)
    if isinstance(ctx.dev, DxlMX64) and kind == "limit":
        return NearestLimit(ctx)
    if isinstance(ctx.dev, Create2) and kind in ("wall", "spin"):
        return Create2Pattern(ctx, kind)
    if isinstance(ctx.dev, Create2) and kind == "wheel_drop":
        return WheelDrop(ctx)
    raise ValueError(f"no sequence {kind!r} for {type(ctx.dev).__name__}")


def sequences(task_name: str) -> tuple[str, ...]:
    """The sequences run on a task: the common ones, then its robot's adversarial ones."""
    (dev,) = load_task(task_name, []).devices.values()
    return (*COMMON, *ENVELOPES[type(dev)].adversarial)


# -- running ----------------------------------------------------------------------------------
@dataclass
class Result:
    task: str
    kind: str
    robot: str
    steps: int
    envelope: Envelope
    done: int = 0  # steps run
    episodes: int = 0
    stopped: list[str] = field(default_factory=list)  # runs a safety rule stopped (restarted)
    seconds: float = 0.0

    @property
    def violations(self) -> int:
        return self.envelope.violations


def _open(task_name: str, seed: int, env_check: Envelope | None):
    """A fresh env on the simulated clock whose simulator is probed by ``env_check``."""
    task = load_task(task_name, [])
    ((name, dev),) = task.devices.items()
    check = env_check or ENVELOPES[type(dev)](dev)
    if env_check is not None:
        check.dev = dev
    probes: list[ProbedSim] = []
    make = dev.make_sim

    def probed(rng: np.random.Generator) -> SimDevice:
        probes.append(ProbedSim(make(rng), check))
        return probes[-1]

    dev.make_sim = probed  # every simulator the runtime builds (restarts too) is probed
    env = TimedEnv(task, clock="sim")
    commands = [a.command_name for a in task.actions]
    return env, name, dev, check, probes, commands


def run(task_name: str, kind: str, steps: int, seed: int = 0) -> Result:
    """Run ``steps`` env steps of sequence ``kind`` on ``task_name``, every cycle checked."""
    t0 = time.perf_counter()
    env, name, dev, check, probes, commands = _open(task_name, seed, None)
    rng = np.random.default_rng(seed)
    res = Result(task_name, kind, check.robot, steps, check)
    buffered = 0
    while res.done < steps:
        ctx = Context(env, name, dev, probes.__getitem__, rng, commands, dev.hold_command())
        seq = make_sequence(kind, ctx)
        try:
            env.reset(seed=seed + len(res.stopped))
            _drive(env, name, seq, res)
        except (RunStopped, DeviceError) as exc:  # a safety rule ended the run: start over
            res.stopped.append(str(exc))
        finally:
            buffered += _buffered(env)
            env.close()
        if res.done < steps:
            env, name, dev, check, probes, commands = _open(task_name, seed, check)
    if buffered != check.packets:
        raise RuntimeError(f"{check.packets} packets checked, {buffered} buffered")
    res.seconds = time.perf_counter() - t0
    return res


def _buffered(env: TimedEnv) -> int:
    """Packets the env's runtime buffered (0 when it never started)."""
    try:
        return env.runtime.buffer(0).count
    except (RuntimeError, IndexError):
        return 0


def _drive(env: TimedEnv, name: str, seq: Sequence, res: Result) -> None:
    zero = np.zeros(env.action_space.shape)
    while res.done < res.steps:
        a = seq.next()
        if isinstance(a, tuple):
            env.command(name, a)
            a = zero
        _, _, term, trunc, _ = env.step(a)
        res.done += 1
        if term or trunc:
            res.episodes += 1
            seq.episode_end()
            env.reset()


def run_task(task_name: str, steps: int, seed: int = 0,
             kinds: tuple[str, ...] | None = None) -> Iterator[Result]:
    for kind in kinds or sequences(task_name):
        yield run(task_name, kind, steps, seed)


def report(res: Result) -> str:
    env = res.envelope
    lines = [f"  {res.kind:12s} {res.steps:,d} steps, {res.episodes:,d} episodes, "
             f"{env.packets:,d} packets, {res.violations} violations "
             f"({res.seconds:.1f} s, {res.steps / res.seconds:,.0f} steps/s)"
             + (f"; {len(res.stopped)} runs stopped by a safety rule: {res.stopped[0]}"
                if res.stopped else "")]
    lines += [lim.row() for lim in env.limits]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS),
                    help="comma-separated task names (default: all six)")
    ap.add_argument("--steps", type=int, default=100_000, help="env steps per sequence")
    ap.add_argument("--sequences", default="", help="comma-separated (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    kinds = tuple(k for k in args.sequences.split(",") if k) or None
    totals: dict[str, list[int]] = {}
    print(f"{args.steps:,d} steps per sequence; every read-write cycle checked (resets "
          "included); exact limits (slack 1e-9)")
    for task_name in (t for t in args.tasks.split(",") if t):
        print(f"{task_name}:")
        for res in run_task(task_name, args.steps, args.seed, kinds):
            print(report(res), flush=True)
            tot = totals.setdefault(res.robot, [0, 0, 0, 0])
            tot[0] += res.steps
            tot[1] += res.envelope.packets
            tot[2] += res.violations
            tot[3] += len(res.stopped)
    for robot, (steps, packets, violations, stopped) in totals.items():
        print(f"{robot}: {steps:,d} steps, {packets:,d} packets checked, {violations} "
              f"violations, {stopped} runs stopped by a safety rule")


if __name__ == "__main__":
    main()
