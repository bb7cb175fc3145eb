"""What every learning agent shares: the study's hyper-parameter names resolved for one task,
observation scaling, and checkpoint files that load safely.

Resolution order of a learner's hyper-parameters (:func:`resolve_hyperparameters`):

1. the algorithm's defaults (:data:`DEFAULTS`, common library defaults, not from the study);
2. one configuration of the study's search, if the agent names one: ``paper_config: k`` (the
   study's own k-th of 30, ``conf/search/paper_search_configs.json``, as the study ran it: only
   gamma and lambda are mapped, from the task's episode length ``N``; its network sizes were
   capped for the study's two tasks and may exceed 100,000 weights on a task with more
   observations) or ``search_draw: k`` (the k-th configuration freshly drawn from
   ``search_seed``, mapped to the composed task: ``N`` for gamma and lambda, the observation and
   action sizes for the 100,000-weight cap);
3. every hyper-parameter the agent's YAML sets explicitly (``None`` = not set).

Discounts take one of three forms: ``gamma`` directly, ``c_gamma`` (``gamma = 1 - 1/(c N)``) or
``u_gamma`` (the unit draw on the log scale of ``c``); likewise ``lam`` / ``c_lambda`` /
``u_lambda``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from taskforge import search
from taskforge.agents.base import AgentSpec
from taskforge.errors import ConfigError
from taskforge.params import param

#: the hyper-parameters each algorithm has, in the study's names
STUDY_NAMES: dict[str, tuple[str, ...]] = {
    "TRPO": ("batch_size", "vf_step_size", "delta_kl", "hidden_layers", "hidden_size",
             "gamma", "lambda"),
    "PPO": ("batch_size", "step_size", "opt_batch_size", "hidden_layers", "hidden_size",
            "gamma", "lambda"),
    "Soft-Q": ("batch_size", "step_size", "epochs", "reward_scale", "hidden_layers",
               "hidden_size", "gamma"),
    "DDPG": ("batch_size", "step_size", "exploration_sigma", "reward_scale", "hidden_layers",
             "hidden_size", "gamma"),
}

#: used where neither a configuration nor the YAML gives a value
DEFAULTS: dict[str, dict[str, float | int]] = {
    "TRPO": {"batch_size": 2048, "vf_step_size": 1e-3, "delta_kl": 0.01, "hidden_layers": 2,
             "hidden_size": 64, "gamma": 0.99, "lambda": 0.95},
    "PPO": {"batch_size": 2048, "step_size": 3e-4, "opt_batch_size": 64, "hidden_layers": 2,
            "hidden_size": 64, "gamma": 0.99, "lambda": 0.95},
    "Soft-Q": {"batch_size": 128, "step_size": 3e-4, "epochs": 1, "reward_scale": 10.0,
               "hidden_layers": 2, "hidden_size": 128, "gamma": 0.99},
    "DDPG": {"batch_size": 64, "step_size": 1e-3, "exploration_sigma": 0.3, "reward_scale": 1.0,
             "hidden_layers": 2, "hidden_size": 64, "gamma": 0.99},
}


@dataclass(frozen=True)
class StudyParams:
    """The fields every learner has: configuration choice, network, discount.

    Every hyper-parameter is ``None`` by default: "from the configuration, else the default".
    """

    paper_config: int | None = param(None, ge=0, le=29,
                                     doc="one of the study's 30 configurations (0-29)")
    search_draw: int | None = param(None, ge=0,
                                    doc="the k-th configuration drawn from search_seed")
    search_seed: int = param(0, ge=0, doc="seed of the random search's draws")
    batch_size: int | None = param(None, ge=1, doc="samples per update (study name)")
    hidden_layers: int | None = param(None, ge=1, le=8)
    hidden_size: int | None = param(None, ge=1)
    gamma: float | None = param(None, gt=0.0, lt=1.0, doc="discount, directly")
    c_gamma: float | None = param(None, gt=0.0, doc="gamma = 1 - 1/(c_gamma N)")
    u_gamma: float | None = param(None, ge=0.0, le=1.0, doc="unit draw of c_gamma")
    normalize_obs: bool = param(True, doc="scale each bounded observation to [-1, 1]")
    threads: int = param(1, ge=1, le=64, doc="torch threads (1 is fastest for small networks)")


def resolve_hyperparameters(algorithm: str, params: Any, spec: AgentSpec,
                            path: str = "agent") -> tuple[dict[str, float | int], str]:
    """The study-named hyper-parameters of ``params`` for the task of ``spec``, and the label
    of the configuration they came from (``paper-07``, ``draw-s0-012``, ``custom-<hash>``,
    ``default``). Raises ConfigError naming the key path of a contradiction."""
    n, n_in, n_out = spec.episode_steps, _size(spec.observation_space), _size(spec.action_space)
    values: dict[str, float | int] = dict(DEFAULTS[algorithm])
    label = "default"
    if params.paper_config is not None and params.search_draw is not None:
        raise ConfigError(f"{path}.search_draw", "either paper_config or search_draw, not both",
                          params.search_draw)
    if params.paper_config is not None:
        values.update(search.paper_configs(algorithm, n=n)[params.paper_config])
        label = f"paper-{params.paper_config:02d}"
    elif params.search_draw is not None:
        units = drawn_units(algorithm, params.search_seed, params.search_draw)
        values.update(search.to_params(algorithm, units, n=n, n_in=n_in, n_out=n_out))
        label = f"draw-s{params.search_seed}-{params.search_draw:03d}"
    explicit = _explicit(algorithm, params, n, path)
    values.update(explicit)
    if explicit and label == "default":
        label = "custom-" + _digest(explicit)
    elif explicit:
        label += "+" + _digest(explicit)
    values = {k: values[k] for k in STUDY_NAMES[algorithm]}
    return values, label


def drawn_units(algorithm: str, seed: int, index: int) -> dict[str, float]:
    """The ``index``-th configuration (unit draws) of the random search seeded with ``seed``."""
    rng = np.random.default_rng(seed)
    units = {}
    for _ in range(index + 1):
        units = search.draw(algorithm, rng)
    return units


def _explicit(algorithm: str, params: Any, n: int, path: str) -> dict[str, float | int]:
    out: dict[str, float | int] = {}
    fields = {f.name for f in dataclasses.fields(params)}
    for name in STUDY_NAMES[algorithm]:
        if name in ("gamma", "lambda"):
            continue
        value = getattr(params, name, None) if name in fields else None
        if value is not None:
            out[name] = value
    for d in search.DISCOUNTS[algorithm]:
        attr = "lam" if d == "lambda" else d
        forms = {attr: getattr(params, attr, None), f"c_{d}": getattr(params, f"c_{d}", None),
                 f"u_{d}": getattr(params, f"u_{d}", None)}
        given = {k: v for k, v in forms.items() if v is not None}
        if len(given) > 1:
            raise ConfigError(f"{path}.{sorted(given)[1]}", f"one of {', '.join(forms)}",
                              f"{len(given)} of them ({', '.join(sorted(given))})")
        for k, v in given.items():
            if k == attr:
                out[d] = float(v)
            elif k.startswith("c_"):
                out[d] = 1.0 - 1.0 / (float(v) * n)
            else:
                out[d] = search.discount(float(v), n)
            if not 0.0 < out[d] < 1.0:
                raise ConfigError(f"{path}.{k}", f"a value giving {d} in (0, 1) for N = {n}", v)
    return out


def _digest(values: dict) -> str:
    text = json.dumps(values, sort_keys=True, default=float)
    return hashlib.sha1(text.encode()).hexdigest()[:8]


def _size(space: gym.spaces.Box) -> int:
    return int(np.prod(space.shape))


def net_arch(values: dict) -> list[int]:
    """Hidden layer sizes of the policy and value networks."""
    return [int(values["hidden_size"])] * int(values["hidden_layers"])


class ObsScaler:
    """Affine map of each observation dimension with finite bounds onto [-1, 1] (dimensions
    with an infinite bound pass through). Stateless: the bounds are the task's own."""

    def __init__(self, space: gym.spaces.Box, enabled: bool = True):
        low = np.asarray(space.low, dtype=np.float64)
        high = np.asarray(space.high, dtype=np.float64)
        finite = np.isfinite(low) & np.isfinite(high) & (high > low) & enabled
        self.mid = np.where(finite, (high + low) / 2.0, 0.0).astype(np.float32)
        self.half = np.where(finite, (high - low) / 2.0, 1.0).astype(np.float32)
        n = low.shape
        self.space = gym.spaces.Box(-np.inf, np.inf, shape=n, dtype=np.float32)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, dtype=np.float32) - self.mid) / self.half).astype(np.float32)


class SpacesEnv(gym.Env):
    """An env that has only spaces: stable-baselines3 builds its models from an env, but the
    run loop, not the library, steps the real one (see ``taskforge.agents.sb3``)."""

    def __init__(self, observation_space: gym.spaces.Space, action_space: gym.spaces.Space):
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed=None, options=None):  # pragma: no cover - never stepped
        raise RuntimeError("SpacesEnv is not steppable; the run loop steps the task")

    def step(self, action):  # pragma: no cover - never stepped
        raise RuntimeError("SpacesEnv is not steppable; the run loop steps the task")


# -- checkpoint files ----------------------------------------------------------------------
def save_torch(obj: dict, path: Path) -> None:
    """``torch.save`` of tensors, numbers, strings, lists and dicts only (what
    ``weights_only=True`` loads)."""
    import torch

    torch.save(obj, path)


def load_torch(path: Path) -> dict:
    """Load a file of :func:`save_torch` without unpickling code (``weights_only=True``)."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def save_arrays(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Numeric arrays to ``.npz`` (loaded with ``allow_pickle=False``)."""
    with path.open("wb") as fh:
        np.savez(fh, **arrays)


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def generator_state(rng: np.random.Generator) -> str:
    """A numpy Generator's state as JSON text (stored in checkpoints, restored exactly)."""
    return json.dumps(rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, text: str) -> None:
    rng.bit_generator.state = json.loads(text)


def torch_threads(n: int) -> None:
    """Use ``n`` intra-op threads (small networks run fastest, and repeatably, on one)."""
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
