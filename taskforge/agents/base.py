"""The agent interface: learners and scripted controllers alike.

An agent is built from its validated params and an :class:`AgentSpec` that describes the task it
acts in (spaces, the named observation layout, the action map), and is driven by the run loop:
``reset`` at each episode start, ``act`` each step, ``observe`` after each step.

Learners (``learns = True``) add, for the run loop of ``taskforge.run``:

* ``update_due()`` / ``update()``: checked after every step; when an update is due the run holds
  the robot in its safe state, calls ``update()``, and starts a fresh cycle with a fresh
  observation (a *learning-update pause*, logged). Work short enough for one action cycle (an
  off-policy gradient step) may instead run inside ``observe``.
* ``save(dir)`` / ``load(dir)``: the agent's whole state (weights, optimizers, buffers, RNG
  states, counters) into an empty directory the run makes atomic; files load without unpickling
  code (``torch.load(..., weights_only=True)``, ``.npz`` without pickle).
* ``hyperparameters()`` / ``configuration()``: the resolved values in the study's names and the
  label of the search configuration they came from, written to ``run.json`` for the report.
* ``pop_metrics()``: scalars (losses...) since the last call, logged to TensorBoard.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from taskforge.errors import ConfigError, UnknownNameError


@dataclass(frozen=True)
class AgentSpec:
    """What an agent knows about its task."""

    task: str
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box
    #: observation slice label -> (start, stop)
    layout: dict[str, tuple[int, int]]
    #: action dimension name -> (low, high) in device units
    action_ranges: dict[str, tuple[float, float]]
    action_cycle: float
    episode_steps: int
    #: the task's device names
    devices: tuple[str, ...] = ()

    def slice(self, label: str, path: str) -> slice:
        if label not in self.layout:
            raise UnknownNameError(path, "observation of this task", label, self.layout)
        start, stop = self.layout[label]
        return slice(start, stop)

    def index(self, label: str, path: str) -> int:
        s = self.slice(label, path)
        if s.stop - s.start != 1:
            raise ConfigError(path, "an observation of one element", label)
        return s.start


class Agent(abc.ABC):
    """Base class of registered agents."""

    Params: ClassVar[type]
    #: the study's algorithm name (``PPO``...) of a learner; None for scripted agents
    algorithm: ClassVar[str | None] = None
    #: True for learners: the run checkpoints them and pauses the robot for their updates
    learns: ClassVar[bool] = False

    def __init__(self, params: Any, spec: AgentSpec, *, seed: int, path: str = "agent"):
        self.params = params
        self.spec = spec
        self.rng = np.random.default_rng(seed)

    def reset(self, obs: np.ndarray, info: dict) -> None:
        """Called with the first observation of each episode."""

    @abc.abstractmethod
    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        """The normalized action for ``obs``."""

    def observe(self, obs, action, reward, terminated, truncated, info) -> None:
        """Called after each step (learners store the transition)."""

    def commands(self) -> dict[str, tuple]:
        """Device commands (device name -> full command tuple) that replace the action map
        for the next step; scripted agents that drive a device in its own terms use it."""
        return {}

    @classmethod
    def validate(cls, params: Any, spec: AgentSpec, path: str = "agent") -> None:
        """Check ``params`` against the task of ``spec`` without building anything (what
        ``taskforge check`` and a run do before any device is opened); ConfigError naming the
        key path. Learners resolve their hyper-parameters here."""

    # -- learners (see the module docstring); scripted agents keep these defaults ----------
    def update_due(self) -> bool:
        """A learning update is due now (checked after each step)."""
        return False

    def update(self) -> None:
        """Run the due learning update (the robot is held safe meanwhile)."""

    def save(self, directory: Path) -> None:
        """Write the whole agent state into ``directory`` (exists, empty). Here: the random
        generator's state (what a scripted agent has); learners save everything they have."""
        import json

        (directory / "rng.json").write_text(json.dumps(self.rng.bit_generator.state))

    def load(self, directory: Path) -> None:
        """Restore the state :meth:`save` wrote."""
        import json

        path = directory / "rng.json"
        if path.exists():
            self.rng.bit_generator.state = json.loads(path.read_text())

    def hyperparameters(self) -> dict[str, Any]:
        """The resolved hyper-parameters, in the study's names."""
        return {}

    def configuration(self) -> str | None:
        """Label of the search configuration (``paper-07``...); None for scripted agents."""
        return None

    def pop_metrics(self) -> dict[str, float]:
        """Training scalars accumulated since the last call."""
        return {}
