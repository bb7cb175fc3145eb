"""Target generators: a fixed-per-episode uniform angle, and a moving angle."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.parts import BuildContext, Target
from taskforge.registry import register


@dataclass(frozen=True)
class UniformAngleParams:
    low_deg: float = param(ge=-360.0, le=360.0, unit="deg")
    high_deg: float = param(ge=-360.0, le=360.0, unit="deg")


def _check_range(low: float, high: float, path: str) -> None:
    if not low < high:
        raise ConfigError(f"{path}.high_deg", f"a value above low_deg ({low:g})", high)


@register("target", "uniform_angle")
class UniformAngle(Target):
    """An angle (rad) drawn uniformly in [low_deg, high_deg] each episode."""

    Params = UniformAngleParams

    def __init__(self, params: UniformAngleParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        _check_range(params.low_deg, params.high_deg, path)
        name = path.rsplit(".", 1)[-1]
        self.names = (name,)
        self.low = (math.radians(params.low_deg),)
        self.high = (math.radians(params.high_deg),)
        self._value = ((self.low[0] + self.high[0]) / 2.0,)

    def draw(self, rng: np.random.Generator) -> None:
        self._value = (float(rng.uniform(self.low[0], self.high[0])),)

    def value(self, t: float) -> tuple[float, ...]:
        return self._value


@dataclass(frozen=True)
class MovingAngleParams:
    low_deg: float = param(ge=-360.0, le=360.0, unit="deg", doc="start range low")
    high_deg: float = param(ge=-360.0, le=360.0, unit="deg", doc="start range high")
    end_deg: float = param(0.0, ge=-360.0, le=360.0, unit="deg", doc="where it is at episode end")


@register("target", "moving_angle")
class MovingAngle(Target):
    """Starts uniformly in [low_deg, high_deg] and moves at constant speed to reach ``end_deg``
    at the end of the episode (so direction and speed differ per episode). Before the start it
    holds its start value; after the end, the end value."""

    Params = MovingAngleParams

    def __init__(self, params: MovingAngleParams, ctx: BuildContext, *, path: str):
        super().__init__(params, ctx, path=path)
        _check_range(params.low_deg, params.high_deg, path)
        name = path.rsplit(".", 1)[-1]
        self.names = (name,)
        lo = min(params.low_deg, params.end_deg)
        hi = max(params.high_deg, params.end_deg)
        self.low, self.high = (math.radians(lo),), (math.radians(hi),)
        self._end = math.radians(params.end_deg)
        self._duration = ctx.timing.steps * ctx.timing.action_cycle
        self._start = self._end
        self._speed = 0.0

    def draw(self, rng: np.random.Generator) -> None:
        p = self.params
        self._start = math.radians(float(rng.uniform(p.low_deg, p.high_deg)))
        self._speed = (self._end - self._start) / self._duration

    def value(self, t: float) -> tuple[float, ...]:
        if t <= 0.0:
            return (self._start,)
        if t >= self._duration:
            return (self._end,)
        return (self._start + self._speed * t,)
