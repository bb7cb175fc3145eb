"""Termination terms: the time limit and device limits."""

from __future__ import annotations

from dataclasses import dataclass

from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.parts import BuildContext, StepState, TerminationTerm
from taskforge.registry import register


@dataclass(frozen=True)
class TimeLimitParams:
    steps: int | None = param(None, ge=1, doc="episode length in steps (default: from timing)")


@register("termination", "time_limit")
class TimeLimit(TerminationTerm):
    """Truncates the episode after ``timing.episode`` seconds (or ``steps`` steps)."""

    Params = TimeLimitParams
    truncates = True

    def __init__(self, params: TimeLimitParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self.steps = params.steps or ctx.timing.steps

    def check(self, state: StepState) -> str | None:
        return "time limit" if state.step >= self.steps else None


@dataclass(frozen=True)
class DeviceLimitParams:
    device: str = param(doc="device name in this task")
    field: str = param(doc="packet field, e.g. temperature_c")
    above: float | None = param(None, doc="end the episode when the field exceeds this")
    below: float | None = param(None, doc="end the episode when the field falls below this")
    fatal: bool = param(False, doc="stop the whole run instead of only the episode")
    truncate: bool = param(True, doc="report the end as a truncation (a safety stop is not a "
                                     "terminal state of the task), not a termination")


@register("termination", "device_limit")
class DeviceLimit(TerminationTerm):
    """Ends the episode (or the run, if ``fatal``) when a device field leaves its limits."""

    Params = DeviceLimitParams

    def __init__(self, params: DeviceLimitParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        if params.above is None and params.below is None:
            raise ConfigError(f"{path}.above", "a limit: 'above' or 'below' (or both)",
                              hint="neither is set")
        if params.above is not None and params.below is not None \
                and not params.below < params.above:
            raise ConfigError(f"{path}.above", f"a value above 'below' ({params.below:g})",
                              params.above)
        self._dev, self._idx = ctx.field(params.device, params.field, f"{path}.field",
                                         f"{path}.device")
        self._above = float("inf") if params.above is None else params.above
        self._below = float("-inf") if params.below is None else params.below
        self.fatal = params.fatal
        self.truncates = params.truncate

    def check(self, state: StepState) -> str | None:
        value = state.latest[self._dev][self._idx]
        p = self.params
        if value > self._above:
            return f"{p.device}.{p.field} = {value:g} above the limit {p.above:g}"
        if value < self._below:
            return f"{p.device}.{p.field} = {value:g} below the limit {p.below:g}"
        return None
