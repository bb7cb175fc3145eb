"""Validate a task configuration and compose it into a :class:`Task` of built parts.

``compose_task(cfg)`` is pure: it builds parameter dataclasses and part objects, checks names,
fields, units, timing and windows, and raises one :class:`~taskforge.errors.ConfigError` naming the
key path (``task.rewards.distance.weight``) on the first problem. It opens nothing: devices are
opened later, by a runtime, only once a Task exists.

The task file's top-level keys (all under ``task.`` in the composed Hydra config):

``name``          display name, also the gymnasium id ``taskforge/<name>-v0``
``timing``        ``action_cycle``, ``episode`` (s), ``reward_scale``, ``reward_reference_cycle``
``devices``       mapping name -> ``{type: <device>, ...device params}``
``actions``       list of ``{device, command, range: [low, high]}``, one per action dimension
``targets``       mapping name -> ``{type: <target>, ...params}``
``observations``  list of ``{type: <observation>, ...params}``
``rewards``       mapping name -> ``{type: <reward>, weight, ...params}``
``terminations``  list of ``{type: <termination>, ...params}``
``reset``         list of ``{type: <reset>, when: <condition>, ...params}``
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from taskforge import conditions
from taskforge.devices.base import Device
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.params import build_params, convert, join, param
from taskforge.parts import (
    BuildContext,
    ObservationTerm,
    ResetStep,
    RewardTerm,
    Target,
    TerminationTerm,
    Timing,
)
from taskforge.registry import REGISTRY

TOP_KEYS = (
    "name", "description", "timing", "devices", "actions", "targets", "observations", "rewards",
    "terminations", "reset",
)
_TOL = 1e-9


@dataclass(frozen=True)
class TimingParams:
    action_cycle: float = param(gt=0.0, le=10.0, unit="s", doc="agent step period")
    episode: float = param(gt=0.0, unit="s", doc="episode duration")
    reward_scale: float = param(1.0, doc="multiplies every reward")
    reward_reference_cycle: float | None = param(
        None, gt=0.0, unit="s", doc="if set, rewards are also scaled by action_cycle / this"
    )


@dataclass(frozen=True)
class ActionDim:
    """One action dimension: normalized [-1, 1] -> ``low..high`` of a device command field."""

    device: int
    device_name: str
    command: int
    command_name: str
    low: float
    high: float

    @property
    def name(self) -> str:
        return f"{self.device_name}.{self.command_name}"


@dataclass(frozen=True)
class ObsSlice:
    """Where one observation term sits in the observation vector."""

    name: str
    type: str
    start: int
    stop: int
    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]


@dataclass(frozen=True)
class WeightedReward:
    name: str
    type: str
    weight: float
    term: RewardTerm


@dataclass(frozen=True)
class ResetEntry:
    type: str
    when: str | None
    condition: Any  # Callable[[Mapping[str, bool]], bool] | None
    step: ResetStep


@dataclass
class Task:
    """A composed task: validated, built parts. Holds no open device."""

    name: str
    timing: Timing
    devices: dict[str, Device]
    actions: list[ActionDim]
    targets: dict[str, Target]
    observations: list[ObservationTerm]
    layout: list[ObsSlice]
    rewards: list[WeightedReward]
    terminations: list[TerminationTerm]
    reset: list[ResetEntry]
    config: dict = field(default_factory=dict)
    outcome_flags: tuple[str, ...] = ()

    @property
    def gym_id(self) -> str:
        return gym_id(self.name)

    @property
    def obs_dim(self) -> int:
        return self.layout[-1].stop if self.layout else 0


def gym_id(name: str) -> str:
    return f"taskforge/{name}-v0"


def compose_task(cfg: Any, path: str = "task") -> Task:
    """Validate task config ``cfg`` (a mapping; DictConfig accepted) and build its parts."""
    data = _plain(cfg, path)
    if not isinstance(data, Mapping):
        raise ConfigError(path, "a task mapping", data)
    for key in data:
        if key not in TOP_KEYS:
            raise UnknownNameError(f"{path}.{key}", "task key", str(key), TOP_KEYS)
    for key in ("name", "timing", "devices", "actions"):
        if key not in data:
            raise ConfigError(f"{path}.{key}", "a value", hint="missing")
    name = data["name"]
    if not isinstance(name, str) or not name.replace("-", "_").isidentifier():
        raise ConfigError(f"{path}.name",
                          "a name of letters, digits, '-' and '_' that starts with a letter", name)
    timing = _timing(data["timing"], f"{path}.timing")
    devices = _devices(data["devices"], timing, f"{path}.devices")
    index = {n: i for i, n in enumerate(devices)}
    actions = _actions(data["actions"], devices, index, f"{path}.actions")
    ctx = BuildContext(devices, index, timing, len(actions), [a.name for a in actions])
    ctx.targets.update(_build_map(data.get("targets"), "target", ctx, f"{path}.targets"))
    observations = _build_list(data.get("observations"), "observation", ctx,
                               f"{path}.observations")
    if not observations:
        raise ConfigError(f"{path}.observations", "at least one observation term", [])
    _check_labels(observations, f"{path}.observations")
    rewards = _rewards(data.get("rewards"), ctx, f"{path}.rewards")
    terminations = _build_list(data.get("terminations"), "termination", ctx,
                               f"{path}.terminations")
    flags = tuple(sorted({f for p in [*(r.term for r in rewards), *terminations]
                          for f in p.outcome_flags()}))
    reset = _reset(data.get("reset"), ctx, flags, f"{path}.reset")
    return Task(
        name=name,
        timing=timing,
        devices=devices,
        actions=actions,
        targets=ctx.targets,
        observations=observations,
        layout=_layout(observations, data.get("observations") or []),
        rewards=rewards,
        terminations=terminations,
        reset=reset,
        config=data,
        outcome_flags=flags,
    )


# -- sections -------------------------------------------------------------------------------
def _timing(data: Any, path: str) -> Timing:
    tp = build_params(TimingParams, data, path)
    if tp.episode + _TOL < tp.action_cycle:
        raise ConfigError(f"{path}.episode", f"at least one action cycle ({tp.action_cycle} s)",
                          tp.episode)
    scale = tp.reward_scale
    if tp.reward_reference_cycle is not None:
        scale *= tp.action_cycle / tp.reward_reference_cycle
    steps = math.floor(tp.episode / tp.action_cycle + 1e-6)
    return Timing(tp.action_cycle, tp.episode, scale, steps)


def _devices(data: Any, timing: Timing, path: str) -> dict[str, Device]:
    if not isinstance(data, Mapping) or not data:
        raise ConfigError(path, "a mapping of device name -> {type: ..., ...}", data)
    out: dict[str, Device] = {}
    for name, spec in data.items():
        sub = f"{path}.{name}"
        if not str(name).isidentifier():
            raise ConfigError(sub, "a device name that is an identifier", name)
        cls, params = _typed(spec, "device", sub)
        dev = cls(params, name=str(name))
        _check_rw_cycle(dev, timing, f"{sub}.rw_cycle")
        if params.command_timeout <= timing.action_cycle:
            raise ConfigError(f"{sub}.command_timeout",
                              f"a timeout longer than the action cycle ({timing.action_cycle} s)",
                              params.command_timeout)
        dev.validate(sub)
        out[str(name)] = dev
    return out


def _check_rw_cycle(dev: Device, timing: Timing, path: str) -> None:
    rw = dev.rw_cycle
    if rw <= 0:
        raise ConfigError(path, "a positive read-write cycle in seconds", rw)
    ratio = timing.action_cycle / rw
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ConfigError(
            path,
            f"a read-write cycle that divides the action cycle {timing.action_cycle} s "
            "(the action cycle must be an integer multiple of it)",
            rw,
        )


def _actions(data: Any, devices: dict[str, Device], index: dict[str, int], path: str) -> list:
    if not isinstance(data, Sequence) or isinstance(data, str) or not data:
        raise ConfigError(path, "a non-empty list of {device, command, range}", data)
    out, seen = [], set()
    for k, spec in enumerate(data):
        sub = f"{path}[{k}]"
        if not isinstance(spec, Mapping):
            raise ConfigError(sub, "a mapping {device, command, range}", spec)
        for key in spec:
            if key not in ("device", "command", "range"):
                raise UnknownNameError(f"{sub}.{key}", "action key", str(key),
                                       ("device", "command", "range"))
        dev_name = spec.get("device")
        if not isinstance(dev_name, str) or dev_name not in devices:
            raise UnknownNameError(f"{sub}.device", "device of this task", str(dev_name), devices)
        dev = devices[dev_name]
        cmd = spec.get("command")
        if not isinstance(cmd, str) or cmd not in dev.command_names():
            raise UnknownNameError(f"{sub}.command", f"command of {dev_name!r}", str(cmd),
                                   dev.command_names())
        low, high = _range(spec.get("range"), f"{sub}.range")
        limit = dev.command_limit(cmd)
        if limit is not None and (low < limit[0] - _TOL or high > limit[1] + _TOL):
            raise ConfigError(f"{sub}.range", f"a range within the device limit {list(limit)}",
                              [low, high])
        if (dev_name, cmd) in seen:
            raise ConfigError(f"{sub}.command", "each command driven by one action only", cmd)
        seen.add((dev_name, cmd))
        out.append(ActionDim(index[dev_name], dev_name, dev.command_names().index(cmd), cmd,
                             low, high))
    return out


def _range(value: Any, path: str) -> tuple[float, float]:
    ok = (isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
    if not ok:
        raise ConfigError(path, "a list [low, high] of two numbers", value)
    low, high = float(value[0]), float(value[1])
    if not low < high:
        raise ConfigError(path, "low < high", [low, high])
    return low, high


def _rewards(data: Any, ctx: BuildContext, path: str) -> list[WeightedReward]:
    if data is None:
        return []
    if not isinstance(data, Mapping):
        raise ConfigError(path, "a mapping of term name -> {type, weight, ...}", data)
    out = []
    for name, spec in data.items():
        sub = f"{path}.{name}"
        if not isinstance(spec, Mapping):
            raise ConfigError(sub, "a mapping {type, weight, ...}", spec)
        rest = {k: v for k, v in spec.items() if k != "weight"}
        weight = convert(float, spec.get("weight", 1.0), f"{sub}.weight")
        term = _build_part(rest, "reward", ctx, sub, reserved=("weight",))
        out.append(WeightedReward(str(name), str(spec["type"]), float(weight), term))
    return out


def _reset(data: Any, ctx: BuildContext, flags: tuple[str, ...], path: str) -> list:
    if data is None:
        return []
    if not isinstance(data, Sequence) or isinstance(data, str):
        raise ConfigError(path, "a list of reset steps", data)
    out = []
    for k, spec in enumerate(data):
        sub = f"{path}[{k}]"
        if not isinstance(spec, Mapping):
            raise ConfigError(sub, "a mapping {type, when, ...}", spec)
        when = spec.get("when")
        if isinstance(when, bool):  # YAML reads a bare true/false as a boolean
            when = "true" if when else "false"
        cond = None if when is None else conditions.parse(when, flags, f"{sub}.when")
        rest = {key: v for key, v in spec.items() if key != "when"}
        step = _build_part(rest, "reset", ctx, sub, reserved=("when",))
        out.append(ResetEntry(str(spec["type"]), when, cond, step))
    return out


def _build_map(data: Any, kind: str, ctx: BuildContext, path: str) -> dict:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(path, f"a mapping of name -> {{type: <{kind}>, ...}}", data)
    return {str(n): _build_part(s, kind, ctx, f"{path}.{n}") for n, s in data.items()}


def _build_list(data: Any, kind: str, ctx: BuildContext, path: str) -> list:
    if data is None:
        return []
    if not isinstance(data, Sequence) or isinstance(data, str):
        raise ConfigError(path, f"a list of {{type: <{kind}>, ...}}", data)
    return [_build_part(s, kind, ctx, f"{path}[{k}]") for k, s in enumerate(data)]


def _build_part(spec: Any, kind: str, ctx: BuildContext, path: str,
                reserved: tuple[str, ...] = ()) -> Any:
    cls, params = _typed(spec, kind, path, reserved)
    part = cls(params, ctx, path=path)
    part.type_name = str(spec["type"])  # the registered name, for describe()
    return part


def _typed(spec: Any, kind: str, path: str, reserved: tuple[str, ...] = ()) -> tuple[type, Any]:
    """Look up ``spec['type']`` in the registry and validate the rest against its Params."""
    if not isinstance(spec, Mapping):
        raise ConfigError(path, f"a mapping {{type: <{kind}>, ...}}", spec)
    if "type" not in spec:
        raise ConfigError(f"{path}.type", f"the name of a registered {kind}", hint="missing")
    type_name = spec["type"]
    if not isinstance(type_name, str):
        raise ConfigError(f"{path}.type", f"the name of a registered {kind}", type_name)
    cls = REGISTRY.get(kind, type_name, f"{path}.type")
    params = build_params(cls.Params, {k: v for k, v in spec.items() if k != "type"}, path,
                          ("type", *reserved))
    return cls, params


def _check_labels(terms: list[ObservationTerm], path: str) -> None:
    seen: dict[str, int] = {}
    for k, term in enumerate(terms):
        if term.label in seen:
            raise ConfigError(f"{path}[{k}]", f"an observation not already in the task (it "
                              f"repeats {path}[{seen[term.label]}])", term.label)
        seen[term.label] = k


def _layout(terms: list[ObservationTerm], specs: Sequence[Any]) -> list[ObsSlice]:
    out, start = [], 0
    for term, spec in zip(terms, specs):
        stop = start + term.size
        out.append(ObsSlice(term.label, str(spec["type"]), start, stop, term.names,
                            tuple(term.low), tuple(term.high)))
        start = stop
    return out


def _plain(cfg: Any, path: str) -> Any:
    """A plain container of ``cfg``; interpolation errors become ConfigError at their key."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if not isinstance(cfg, (DictConfig, ListConfig)):
        return cfg
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except Exception as exc:  # interpolation errors carry their own key
        own = cfg._get_full_key(None) or ""
        key = str(getattr(exc, "full_key", "") or "")
        rel = key[len(own):].lstrip(".") if own and key.startswith(own) else key
        raise ConfigError(join(path, rel) if rel else path, "a resolvable value",
                          hint=str(exc).splitlines()[0]) from None
