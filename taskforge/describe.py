"""Human-readable summaries of a composed task (``taskforge check``)."""

from __future__ import annotations

import dataclasses

from taskforge.compose import Task


def _params(obj) -> str:
    items = dataclasses.asdict(obj.params) if dataclasses.is_dataclass(obj.params) else {}
    return ", ".join(f"{k}={v}" for k, v in items.items())


def _num(x: float) -> str:
    return f"{x:.6g}"


def describe_task(task: Task) -> str:
    """The resolved task: devices and cycles, observation slices, actions, rewards, resets."""
    t = task.timing
    lines = [
        f"{task.name}  (gymnasium id {task.gym_id})",
        f"timing: action cycle {t.action_cycle * 1e3:g} ms, episode {t.episode:g} s "
        f"({t.steps} steps), reward scale {_num(t.reward_scale)}",
        "devices:",
    ]
    for dev in task.devices.values():
        lines.append(f"  {dev.describe()}; {t.cycles(dev.rw_cycle)} read-write cycles per "
                     f"action cycle, command timeout {dev.params.command_timeout:g} s")
    lines.append("actions (normalized [-1, 1] -> device units):")
    for k, a in enumerate(task.actions):
        lines.append(f"  [{k}] {a.name}: [{_num(a.low)}, {_num(a.high)}]")
    lines.append(f"observations ({task.obs_dim} values):")
    for s in task.layout:
        bounds = ", ".join(f"[{_num(lo)}, {_num(hi)}]" for lo, hi in zip(s.low, s.high))
        lines.append(f"  [{s.start}:{s.stop}] {s.name} ({s.type}) bounds {bounds}")
    lines.append(f"rewards (sum of weight x term x scale {_num(t.reward_scale)}):")
    for r in task.rewards:
        lines.append(f"  {r.name}: {r.type} weight {_num(r.weight)} ({_params(r.term)})")
    lines.append("terminations:")
    for term in task.terminations:
        kind = "stops the run" if term.fatal else ("truncates" if term.truncates else "ends")
        lines.append(f"  {term.type_name} [{kind}] ({_params(term)})")
    lines.append("targets:")
    for name, target in task.targets.items():
        lines.append(f"  {name}: {target.type_name} ({_params(target)})")
    lines.append("reset:")
    for k, e in enumerate(task.reset, 1):
        when = f" when {e.when!r}" if e.when else ""
        lines.append(f"  {k}. {e.type}{when} ({_params(e.step)})")
    return "\n".join(lines)
