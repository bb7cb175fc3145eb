"""Observation terms: device fields, targets, the previous action.

Each term resolves its device and field names to tuple indices when it is built, and reads the
newest packet of its device's buffer when computed.
"""

from __future__ import annotations

from dataclasses import dataclass

from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.parts import BuildContext, ObservationTerm, StepState
from taskforge.registry import register


@dataclass(frozen=True)
class FieldParams:
    device: str = param(doc="device name in this task")
    field: str = param("", doc="packet field (default depends on the term)")
    scale: float = param(1.0, doc="the value is multiplied by this")


class _FieldTerm(ObservationTerm):
    Params = FieldParams
    default_field = ""

    def __init__(self, params: FieldParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        name = params.field or self.default_field
        if not name:
            raise ConfigError(f"{path}.field", "a packet field name", hint="missing")
        self._dev, self._idx = ctx.field(params.device, name, f"{path}.field", f"{path}.device")
        spec = ctx.devices[params.device].packet_fields[self._idx - 1]
        lo, hi = spec.low * params.scale, spec.high * params.scale
        self.label = f"{params.device}.{name}"
        self.names = (self.label,)
        self.low, self.high = (min(lo, hi),), (max(lo, hi),)
        self._scale = params.scale

    def compute(self, state: StepState) -> tuple[float, ...]:
        return (state.latest[self._dev][self._idx] * self._scale,)


@register("observation", "device_field")
class DeviceField(_FieldTerm):
    """Any packet field of a device, newest value, times ``scale``."""


@register("observation", "joint_position")
class JointPosition(_FieldTerm):
    """Joint angle (``position_rad`` unless ``field`` says otherwise)."""

    default_field = "position_rad"


@register("observation", "joint_velocity")
class JointVelocity(_FieldTerm):
    """Joint speed (``velocity_rad_s`` unless ``field`` says otherwise), times ``scale``."""

    default_field = "velocity_rad_s"


@dataclass(frozen=True)
class TargetParams:
    name: str = param(doc="target name in this task")
    delay_s: float = param(0.0, ge=0.0, le=60.0, unit="s", doc="observe the target this long ago")


@register("observation", "target")
class TargetObservation(ObservationTerm):
    """A target's value now, or ``delay_s`` seconds in the past."""

    Params = TargetParams

    def __init__(self, params: TargetParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self._target = ctx.target(params.name, f"{path}.name")
        self._delay = params.delay_s
        suffix = f"@-{params.delay_s:g}s" if params.delay_s else ""
        self.label = params.name + suffix
        self.names = tuple(n + suffix for n in self._target.names)
        self.low, self.high = self._target.low, self._target.high

    def compute(self, state: StepState) -> tuple[float, ...]:
        return self._target.value(state.t - self._delay)


@dataclass(frozen=True)
class PreviousActionParams:
    scale: float = param(1.0, gt=0.0, doc="the normalized action is multiplied by this")


@register("observation", "previous_action")
class PreviousAction(ObservationTerm):
    """The action of the last step, normalized (zeros after a reset)."""

    Params = PreviousActionParams

    def __init__(self, params: PreviousActionParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        self.label = "previous_action"
        self.names = tuple(f"previous_action.{n}" for n in ctx.action_names)
        self.low = (-params.scale,) * ctx.action_dim
        self.high = (params.scale,) * ctx.action_dim
        self._scale = params.scale

    def compute(self, state: StepState) -> list[float]:
        if self._scale == 1.0:
            return state.action
        return [a * self._scale for a in state.action]


@dataclass(frozen=True)
class WindowMeanParams(FieldParams):
    window: int = param(1, ge=1, doc="how many of the newest packets are averaged")


@register("observation", "window_mean")
class WindowMean(_FieldTerm):
    """Mean of a packet field over the newest ``window`` packets received since the episode's
    reset ended (fewer right after a reset), times ``scale``."""

    Params = WindowMeanParams

    def __init__(self, params: WindowMeanParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        ctx.window(params.device, params.window, f"{path}.window")
        self.label = f"{self.label}@mean{params.window}"
        self.names = (self.label,)

    def compute(self, state: StepState) -> tuple[float, ...]:
        since, i = state.reset_end, self._idx
        values = [p[i] for p in state.buffers[self._dev].window(self.params.window)
                  if p[0] > since] or [state.latest[self._dev][i]]
        return (sum(values) / len(values) * self._scale,)
