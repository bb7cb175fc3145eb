"""``TimedEnv``: the one gymnasium env class for every task.

One step, in order: normalized action -> action map -> device command (the runtime applies the
device's safety filter every read-write cycle) -> wait for the cycle boundary -> newest packets ->
observation terms -> reward terms (weighted sum x reward scale) -> termination terms -> ``info``.

Reset: the reset procedure runs (each step when its ``when`` condition on the previous episode's
outcome holds), the targets are drawn, the step schedule re-phases, and the first observation is
taken one action cycle later, so it is built only from packets newer than the reset's end.

Seeds: ``reset(seed=s)`` seeds the targets, the reset steps and (on the simulated clock) restarts
the simulators from their initial state, so the same seed repeats the same episode exactly. On the
wall clock the robot's physical state is what it is; the seed still fixes targets and resets.

``info`` of every step: ``cycle``, ``lateness`` (s), ``missed`` (cycles), ``packet_age``
(device -> age of its newest packet at the observation, s), ``reward_terms`` (term -> its
scaled, weighted contribution) and, on the last step, ``reason`` and ``outcome`` (the outcome
flags the terms set, e.g. ``["docked"]``).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import gymnasium as gym
import numpy as np

from taskforge.compose import Task
from taskforge.errors import ConfigError, RunStopped
from taskforge.parts import ResetContext, StepState
from taskforge.runtime.base import Runtime


class TimedEnv(gym.Env):
    """A composed task as a gymnasium env (see the module docstring for the contract)."""

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def __init__(self, task: Task, *, clock: str = "sim", runtime: Runtime | None = None):
        if clock not in ("sim", "wall"):
            raise ValueError(f"clock must be 'sim' or 'wall', not {clock!r}")
        self.task = task
        self.clock = clock
        self._runtime = runtime
        self._stack = contextlib.ExitStack()
        low = np.array([v for s in task.layout for v in s.low], dtype=np.float32)
        high = np.array([v for s in task.layout for v in s.high], dtype=np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        n = len(task.actions)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)
        self.layout = {s.name: (s.start, s.stop) for s in task.layout}
        self._devices = list(task.devices.values())
        self._holds = [tuple(d.hold_command()) for d in self._devices]
        self._safes = [tuple(d.safe_command()) for d in self._devices]
        # Action map, grouped by device: (action index, command index, mid, half range).
        self._amap = [
            [(k, a.command, (a.high + a.low) / 2.0, (a.high - a.low) / 2.0)
             for k, a in enumerate(task.actions) if a.device == i]
            for i in range(len(self._devices))
        ]
        self._zero = [0.0] * n
        self._state: StepState | None = None
        self._last: dict[str, bool] = {"first": True}
        self._done = True
        self._scale = task.timing.reward_scale
        self._terms = [(r.name, r.weight * self._scale, r.term) for r in task.rewards]
        self._names = [d.name for d in self._devices]
        self._index = {n: i for i, n in enumerate(self._names)}
        self._override: dict[int, tuple] = {}
        self._held_at = 0.0
        self.missed_total = 0
        #: device counters of the runtime, kept when the env closes
        self.last_telemetry: dict = {}

    # -- runtime ----------------------------------------------------------------------------
    @property
    def runtime(self) -> Runtime:
        if self._runtime is None:
            raise RuntimeError("the env has not been reset yet")
        return self._runtime

    def _start(self, seed: int) -> None:
        if self._runtime is None:
            self._runtime = make_runtime(self.task, self.clock, seed=seed, stack=self._stack)
        self._runtime.start()
        self._runtime.wait_fresh(-math.inf)  # every device has delivered a packet
        bufs = [self._runtime.buffer(i) for i in range(len(self._devices))]
        self._state = StepState(bufs, self.task.targets, list(self._zero), list(self._zero))

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._runtime is None:
            self._start(int(self.np_random.integers(2**31)) if seed is None else seed)
        elif seed is not None and hasattr(self._runtime, "restart"):
            self._runtime.restart(seed)
            self._last = {"first": True}
        rt, st = self._runtime, self._state
        self._hold_all(self._holds)
        ctx = ResetContext(rt, {n: i for i, n in enumerate(self._names)}, self.task.devices,
                           self.task.targets, self.np_random, dict(self._last), [])
        for entry in self.task.reset:
            if entry.condition is None or entry.condition(self._last):
                entry.step.run(ctx)
        for target in self.task.targets.values():
            target.draw(self.np_random)
        self._hold_all(self._holds)
        reset_end = rt.now()
        rt.rephase()
        rt.wait_cycle()  # the first observation: packets newer than the reset's end
        rt.wait_fresh(reset_end)  # (a device that failed reads during that cycle: wait more)
        rt.check()
        st.step, st.t, st.now, st.reset_end = 0, 0.0, rt.now(), reset_end
        st.capture()
        st.action, st.prev_action, st.outcome = list(self._zero), list(self._zero), {}
        for part in (*self.task.observations, *(r.term for r in self.task.rewards),
                     *self.task.terminations):
            part.reset(st)
        self._done = False
        targets = {name: {"value": t.value(0.0), **t.extras()}
                   for name, t in self.task.targets.items()}
        return self._observe(st), {"packet_age": self._ages(st), "reset_log": ctx.log,
                                   "targets": targets}

    def command(self, device: str, command: tuple) -> None:
        """Send ``command`` (device units, every command field) to ``device`` on the next step
        instead of what the action map makes of the action: scripted agents that drive a
        device in its own terms (the UR5 scripted agent's movej) use it. The safety filter
        still applies on every read-write cycle."""
        i = self._index.get(device)
        if i is None:
            raise KeyError(f"no device {device!r} in this task (devices: {self._names})")
        n = len(self._devices[i].command_fields)
        if len(command) != n:
            raise ValueError(f"a command of {device!r} has {n} values, got {len(command)}")
        self._override[i] = tuple(float(v) for v in command)

    def step(self, action: Any):
        if self._done:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        rt, st = self._runtime, self._state
        a = self._clip(action)
        override, self._override = self._override, {}
        for i, dims in enumerate(self._amap):
            if i in override:
                rt.send(i, override[i])
                continue
            cmd = list(self._holds[i])
            for k, c, mid, half in dims:
                cmd[c] = mid + half * a[k]
            rt.send(i, tuple(cmd))
        timing = rt.wait_cycle()
        rt.check()
        st.prev_action = st.action
        st.action = a
        st.step += 1
        st.t = st.step * self.task.timing.action_cycle
        st.now = rt.now()
        st.capture()
        obs = self._observe(st)
        reward, parts = 0.0, {}
        for name, w, term in self._terms:
            v = w * term.compute(st)
            parts[name] = v
            reward += v
        terminated = truncated = False
        reason = None
        for term in self.task.terminations:
            why = term.check(st)
            if why is not None:
                if term.fatal:
                    self._finish(not term.truncates, term.truncates)
                    self._hold_all(self._safes)
                    raise RunStopped(why)
                reason = reason or why
                if term.truncates:
                    truncated = True
                else:
                    terminated = True
        self.missed_total += timing.missed
        info = {"cycle": timing.cycle, "lateness": timing.lateness, "missed": timing.missed,
                "packet_age": self._ages(st), "reward_terms": parts}
        if terminated or truncated:
            info["reason"] = reason
            info["outcome"] = sorted(k for k, v in st.outcome.items() if v)
            self._finish(terminated, truncated)
        return obs, reward, terminated, truncated, info

    def hold(self) -> None:
        """Hold every device in its safe command: the start of a learning-update pause. An
        episode in progress stays open; :meth:`resume` ends the pause (after an episode's
        end, the next ``reset`` does)."""
        if self._runtime is None:
            raise RuntimeError("hold() needs a reset env")
        self._hold_all(self._safes)
        self._held_at = self._runtime.now()

    def resume(self) -> tuple[np.ndarray, dict]:
        """End a pause: re-phase the step schedule, let one action cycle pass with the devices
        still held, and return a fresh observation built only from packets newer than the
        pause's end (the episode's step count does not advance). The next ``step`` then starts
        a fresh cycle, so no transition spans the pause."""
        rt, st = self._runtime, self._state
        pause_end = rt.now()
        rt.rephase()
        rt.wait_cycle()
        rt.wait_fresh(pause_end)
        rt.check()
        st.now = rt.now()
        st.capture()
        st.action = list(self._zero)  # what the robot did last: it was held, not the action
        return self._observe(st), {"packet_age": self._ages(st),
                                   "paused_s": pause_end - self._held_at}

    def close(self) -> None:
        try:
            if self._runtime is not None:
                self.last_telemetry = self._runtime.telemetry()
                self._runtime.close()
        finally:
            self._stack.close()
            self._runtime = None
            self._done = True

    # -- helpers ----------------------------------------------------------------------------
    def _clip(self, action: Any) -> list[float]:
        out = []
        for x in np.asarray(action, dtype=np.float64).reshape(-1).tolist():
            if not math.isfinite(x):
                self._hold_all(self._safes)
                raise ValueError(f"action {action!r} is not finite; the devices were stopped")
            out.append(1.0 if x > 1.0 else (-1.0 if x < -1.0 else x))
        if len(out) != len(self._zero):
            raise ValueError(f"action has {len(out)} values, the task has {len(self._zero)}")
        return out

    def _observe(self, st: StepState) -> np.ndarray:
        values: list[float] = []
        for term in self.task.observations:
            values.extend(term.compute(st))
        return np.array(values, dtype=np.float32)

    def _ages(self, st: StepState) -> dict[str, float]:
        """Age of the packet each device's terms saw, at the observation instant."""
        now = st.now
        return {name: math.inf if p is None else now - p[0]
                for name, p in zip(self._names, st.latest)}

    def _hold_all(self, commands: list[tuple]) -> None:
        for i, cmd in enumerate(commands):
            self._runtime.send(i, cmd)

    def _finish(self, terminated: bool, truncated: bool) -> None:
        self._done = True
        self._hold_all(self._holds)
        self._last = {"terminated": terminated, "truncated": truncated, **self._state.outcome}


def make_runtime(task: Task, clock: str, *, seed: int, stack: contextlib.ExitStack) -> Runtime:
    """The runtime for ``task``: simulators in process, or device loops on the wall clock.

    On the wall clock, a device whose transport is ``sim`` is reached through its protocol
    server (a pty or loopback TCP server started here and stopped with ``stack``), so the real
    driver runs end to end.
    """
    devices = list(task.devices.values())
    check_transports(task, clock)
    if clock == "sim":
        from taskforge.runtime.sim import SimRuntime

        return SimRuntime(devices, task.timing.action_cycle, seed=seed)
    from taskforge.runtime.wall import WallRuntime

    served = [stack.enter_context(d.serve()) if d.is_sim else d for d in devices]
    runtime = WallRuntime(served, task.timing.action_cycle)
    stack.callback(runtime.close)
    return runtime


def check_transports(task: Task, clock: str) -> None:
    """Refuse a real transport, or wire faults, on the simulated clock (it would silently
    simulate instead)."""
    if clock != "sim":
        return
    for name, dev in task.devices.items():
        if not dev.is_sim:
            raise ConfigError(f"task.devices.{name}.transport",
                              "'sim' on the simulated clock (add clock=wall to use a real port)",
                              dev.transport)
        faults = getattr(getattr(dev.params, "sim", None), "faults", ())
        if faults:
            raise ConfigError(f"task.devices.{name}.sim.faults",
                              "no faults on the simulated clock (they act on the protocol "
                              "server's wire: add clock=wall)", list(faults))
