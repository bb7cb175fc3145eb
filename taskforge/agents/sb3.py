"""The study's library algorithms: PPO and DDPG from stable-baselines3, TRPO from sb3-contrib.

The algorithms' mathematics (losses, optimizers, conjugate gradients, buffers, GAE) is the
libraries'. What is written here is only the data collection that ``model.learn()`` would do:
``taskforge.run`` steps the timed env itself, because on a robot the run, not the library, must
decide when the robot is held safe (a learning update is a pause: the robot stops and the next step
starts a fresh cycle with a fresh observation), when a checkpoint is taken (at episode boundaries,
with the partly filled rollout buffer), and how an interrupted run resumes. ``learn()`` would step
straight through a long update with the robot still running its last command. The collection below
follows ``OnPolicyAlgorithm.collect_rollouts`` and ``OffPolicyAlgorithm.collect_rollouts`` of
stable-baselines3 2.x (timeouts bootstrapped with the value function, as there).

The study's names map to the libraries' as follows (``reference/hyperparameters.md``):

=========  =================  ==========================================================
algorithm  study name         library argument
=========  =================  ==========================================================
PPO        batch size         ``n_steps`` (one env), samples per update
PPO        step size          ``learning_rate`` (Adam)
PPO        minibatch size     ``batch_size``
TRPO       batch size         ``n_steps``
TRPO       delta_KL           ``target_kl`` (the trust region's step size)
TRPO       vf step size       ``learning_rate`` (sb3-contrib's is the value function's)
DDPG       step size          ``learning_rate`` (actor and critic)
DDPG       exploration sigma  Ornstein-Uhlenbeck noise sigma (theta 0.15, dt 1: rllab's)
DDPG       reward scale       rewards are multiplied by it before they are stored
all        hidden layers/size ``net_arch`` of policy and value (or Q) networks
all        gamma, lambda      ``gamma``, ``gae_lambda`` (from c_gamma, c_lambda and N)
=========  =================  ==========================================================

Importing this module imports neither torch nor stable-baselines3 (the registry imports every
agent module on a lookup); they load when an agent is built.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from taskforge.agents.base import Agent, AgentSpec
from taskforge.agents.learning import (
    ObsScaler,
    SpacesEnv,
    StudyParams,
    generator_state,
    load_arrays,
    load_torch,
    net_arch,
    resolve_hyperparameters,
    save_arrays,
    save_torch,
    set_generator_state,
    torch_threads,
)
from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.registry import register


# -- params ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class OnPolicyParams(StudyParams):
    """What PPO and TRPO share: GAE's lambda (in three forms, like gamma), the Gaussian
    policy's initial spread."""

    lam: float | None = param(None, ge=0.0, le=1.0, doc="GAE lambda, directly")
    c_lambda: float | None = param(None, gt=0.0, doc="lambda = 1 - 1/(c_lambda N)")
    u_lambda: float | None = param(None, ge=0.0, le=1.0, doc="unit draw of c_lambda")
    log_std_init: float = param(0.0, doc="initial log standard deviation of the policy")


@dataclass(frozen=True)
class PPOParams(OnPolicyParams):
    step_size: float | None = param(None, gt=0.0, doc="Adam learning rate")
    opt_batch_size: int | None = param(None, ge=2, doc="minibatch size of the optimization")
    n_epochs: int = param(10, ge=1, doc="passes over each batch (OpenAI Baselines: 10)")
    clip_range: float = param(0.2, gt=0.0, doc="PPO's clipping parameter")
    ent_coef: float = param(0.0, ge=0.0)


@dataclass(frozen=True)
class TRPOParams(OnPolicyParams):
    vf_step_size: float | None = param(None, gt=0.0, doc="value function's Adam rate")
    delta_kl: float | None = param(None, gt=0.0, doc="trust region: the KL step size")
    vf_minibatch: int = param(64, ge=1, doc="value-function minibatch (Baselines: 64)")
    vf_iters: int = param(5, ge=1, doc="value-function epochs per batch (Baselines: 5)")
    cg_max_steps: int = param(10, ge=1, doc="conjugate-gradient iterations (Baselines: 10)")
    cg_damping: float = param(0.1, ge=0.0)


@dataclass(frozen=True)
class DDPGParams(StudyParams):
    step_size: float | None = param(None, gt=0.0, doc="Adam rate of actor and critic")
    exploration_sigma: float | None = param(None, ge=0.0, doc="OU noise sigma")
    reward_scale: float | None = param(None, gt=0.0, doc="rewards are stored x this")
    ou_theta: float = param(0.15, ge=0.0, doc="OU mean reversion per step (rllab)")
    tau: float = param(0.001, gt=0.0, le=1.0, doc="target network update rate (rllab)")
    buffer_size: int = param(1_000_000, ge=1, doc="replay buffer capacity (rllab)")
    learning_starts: int = param(1000, ge=1, doc="uniform random actions before this")


# -- shared on-policy and off-policy collection -----------------------------------------------
class _Collector:
    """What ``train()`` logs, for :meth:`pop_metrics` (made a stable-baselines3 ``KVWriter``
    by :func:`_logger`, so this module imports without the library)."""

    def __init__(self) -> None:
        self.sums: dict[str, list[float]] = {}

    def write(self, key_values: dict, key_excluded: dict, step: int = 0) -> None:
        for k, v in key_values.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v):
                self.sums.setdefault(k, []).append(float(v))

    def close(self) -> None:
        pass

    def pop(self) -> dict[str, float]:
        out = {k: float(np.mean(v)) for k, v in self.sums.items() if v}
        self.sums = {}
        return out


class _SB3Agent(Agent):
    """What the library adapters share: resolution, model building, logging, checkpoints."""

    learns: ClassVar[bool] = True
    _buffer_attr: ClassVar[str]

    def __init__(self, params: Any, spec: AgentSpec, *, seed: int, path: str = "agent"):
        super().__init__(params, spec, seed=seed, path=path)
        self._values, self._label = self.validate(params, spec, path)
        torch_threads(params.threads)
        self._scale = ObsScaler(spec.observation_space, params.normalize_obs)
        self.model = self._build(seed)
        self._collector = _logger(self.model)
        self._pending: tuple | None = None

    @classmethod
    def validate(cls, params: Any, spec: AgentSpec, path: str = "agent"):
        """Resolve the hyper-parameters and check them together; returns (values, label)."""
        values, label = resolve_hyperparameters(cls.algorithm, params, spec, path)
        cls._check(values, params, path)
        return values, label

    @staticmethod
    def _check(values: dict, params: Any, path: str) -> None:
        """Cross-field checks of the resolved values (ConfigError at ``path``)."""

    def _build(self, seed: int):
        raise NotImplementedError

    def _env(self):
        from stable_baselines3.common.vec_env import DummyVecEnv

        space = self._scale.space
        return DummyVecEnv([lambda: SpacesEnv(space, self.spec.action_space)])

    def hyperparameters(self) -> dict[str, Any]:
        return dict(self._values)

    def configuration(self) -> str:
        return self._label

    def pop_metrics(self) -> dict[str, float]:
        self.model.logger.dump(self.model.num_timesteps)
        return self._collector.pop()

    # -- checkpoints ------------------------------------------------------------------------
    def save(self, directory: Path) -> None:
        import torch

        state = {"parameters": self.model.get_parameters(), "torch_rng": torch.get_rng_state(),
                 "num_timesteps": self.model.num_timesteps, "n_updates": self.model._n_updates}
        save_torch(state, directory / "agent.pt")
        buf = getattr(self.model, self._buffer_attr)
        save_arrays(_buffer_arrays(buf), directory / "buffer.npz")
        np_state = np.random.get_state()
        save_arrays({"mt19937": np_state[1]}, directory / "np_random.npz")
        extra = {"rng": generator_state(self.rng), "np_random": [np_state[2], np_state[3],
                                                                  np_state[4]],
                 "buffer": {"pos": int(buf.pos), "full": bool(buf.full)}, **self._extra_state()}
        (directory / "agent.json").write_text(json.dumps(extra))

    def load(self, directory: Path) -> None:
        import torch

        state = load_torch(directory / "agent.pt")
        self.model.set_parameters(state["parameters"], exact_match=True)
        torch.set_rng_state(state["torch_rng"])
        self.model.num_timesteps = int(state["num_timesteps"])
        self.model._n_updates = int(state["n_updates"])
        extra = json.loads((directory / "agent.json").read_text())
        buf = getattr(self.model, self._buffer_attr)
        _restore_buffer(buf, load_arrays(directory / "buffer.npz"), **extra["buffer"])
        mt = load_arrays(directory / "np_random.npz")["mt19937"]
        pos, has_gauss, cached = extra["np_random"]
        np.random.set_state(("MT19937", mt, int(pos), int(has_gauss), float(cached)))
        set_generator_state(self.rng, extra["rng"])
        self._load_extra(extra)

    def _extra_state(self) -> dict:
        return {}

    def _load_extra(self, extra: dict) -> None:
        pass


def _logger(model) -> _Collector:
    """Give ``model`` a logger whose only output is a collector; return the collector."""
    from stable_baselines3.common.logger import KVWriter, Logger

    collector = type("Collector", (_Collector, KVWriter), {})()
    model.set_logger(Logger(None, [collector]))
    return collector


def _buffer_arrays(buf) -> dict[str, np.ndarray]:
    """The array attributes of a stable-baselines3 buffer, up to its filled size."""
    n = buf.buffer_size if buf.full else buf.pos
    out = {}
    for name, value in vars(buf).items():
        if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == buf.buffer_size:
            out[name] = value[:n]
    return out


def _restore_buffer(buf, arrays: dict[str, np.ndarray], *, pos: int, full: bool) -> None:
    for name, value in arrays.items():
        target = getattr(buf, name)
        target[: len(value)] = value
    buf.pos, buf.full = pos, full


class _OnPolicy(_SB3Agent):
    """PPO and TRPO: fill the rollout buffer step by step; an update is due when it is full."""

    _buffer_attr = "rollout_buffer"

    def __init__(self, params: Any, spec: AgentSpec, *, seed: int, path: str = "agent"):
        super().__init__(params, spec, seed=seed, path=path)
        self._start = True  # the next stored observation begins an episode
        self._last: tuple[np.ndarray, bool] | None = None

    def reset(self, obs: np.ndarray, info: dict) -> None:
        self._start = True

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        import torch

        o = self._scale(obs)
        with torch.no_grad():
            action, value, log_prob = self.model.policy(torch.as_tensor(o[None]))
        a = action.numpy()
        self._pending = (o, a, value, log_prob)
        return np.clip(a[0], -1.0, 1.0).astype(np.float32)

    def observe(self, obs, action, reward, terminated, truncated, info) -> None:
        import torch

        o, a, value, log_prob = self._pending
        o2 = self._scale(obs)
        r = float(reward)
        if truncated and not terminated:  # a time limit: bootstrap as stable-baselines3 does
            with torch.no_grad():
                r += self.model.gamma * float(self.model.policy.predict_values(
                    torch.as_tensor(o2[None]))[0, 0])
        self.model.rollout_buffer.add(o[None], a, np.array([r], dtype=np.float32),
                                      np.array([self._start]), value, log_prob)
        done = bool(terminated or truncated)
        self._start, self._last = done, (o2, done)
        self.model.num_timesteps += 1

    def update_due(self) -> bool:
        return self.model.rollout_buffer.full

    def update(self) -> None:
        import torch

        o2, done = self._last
        buf = self.model.rollout_buffer
        with torch.no_grad():
            last = self.model.policy.predict_values(torch.as_tensor(o2[None]))
        buf.compute_returns_and_advantage(last_values=last, dones=np.array([done]))
        self.model.train()
        buf.reset()

    def _policy_kwargs(self) -> dict:
        import torch

        arch = net_arch(self._values)
        return {"net_arch": {"pi": arch, "vf": arch}, "activation_fn": torch.nn.Tanh,
                "log_std_init": self.params.log_std_init}


@register("agent", "ppo")
class PPOAgent(_OnPolicy):
    """PPO (Schulman et al. 2017) from stable-baselines3, in the study's hyper-parameters."""

    Params = PPOParams
    algorithm = "PPO"

    @staticmethod
    def _check(values: dict, params: Any, path: str) -> None:
        if values["opt_batch_size"] > values["batch_size"]:
            raise ConfigError(f"{path}.opt_batch_size", f"at most batch_size "
                              f"({values['batch_size']})", values["opt_batch_size"])

    def _build(self, seed: int):
        from stable_baselines3 import PPO

        v, p = self._values, self.params
        return PPO("MlpPolicy", self._env(), learning_rate=v["step_size"],
                   n_steps=int(v["batch_size"]), batch_size=int(v["opt_batch_size"]),
                   n_epochs=p.n_epochs, gamma=v["gamma"], gae_lambda=v["lambda"],
                   clip_range=p.clip_range, ent_coef=p.ent_coef,
                   policy_kwargs=self._policy_kwargs(), seed=seed, device="cpu", verbose=0)


@register("agent", "trpo")
class TRPOAgent(_OnPolicy):
    """TRPO (Schulman et al. 2015) from sb3-contrib, in the study's hyper-parameters."""

    Params = TRPOParams
    algorithm = "TRPO"

    def _build(self, seed: int):
        from sb3_contrib import TRPO

        v, p = self._values, self.params
        return TRPO("MlpPolicy", self._env(), learning_rate=v["vf_step_size"],
                    n_steps=int(v["batch_size"]), batch_size=min(p.vf_minibatch,
                                                                 int(v["batch_size"])),
                    gamma=v["gamma"], gae_lambda=v["lambda"], target_kl=v["delta_kl"],
                    n_critic_updates=p.vf_iters, cg_max_steps=p.cg_max_steps,
                    cg_damping=p.cg_damping, policy_kwargs=self._policy_kwargs(), seed=seed,
                    device="cpu", verbose=0)


@register("agent", "ddpg")
class DDPGAgent(_SB3Agent):
    """DDPG (Lillicrap et al. 2016) from stable-baselines3, with rllab's Ornstein-Uhlenbeck
    exploration; gradient steps run inside ``observe`` (one per environment step, short enough
    for the action cycle), so no pause is needed."""

    Params = DDPGParams
    algorithm = "DDPG"
    _buffer_attr = "replay_buffer"

    def __init__(self, params: DDPGParams, spec: AgentSpec, *, seed: int, path: str = "agent"):
        super().__init__(params, spec, seed=seed, path=path)
        self._noise = np.zeros(spec.action_space.shape, dtype=np.float64)
        self._steps = 0

    @staticmethod
    def _check(values: dict, params: Any, path: str) -> None:
        if params.learning_starts < values["batch_size"]:
            raise ConfigError(f"{path}.learning_starts", f"at least batch_size "
                              f"({values['batch_size']})", params.learning_starts)

    def _build(self, seed: int):
        from stable_baselines3 import DDPG

        v, p = self._values, self.params
        return DDPG("MlpPolicy", self._env(), learning_rate=v["step_size"],
                    buffer_size=p.buffer_size, learning_starts=p.learning_starts,
                    batch_size=int(v["batch_size"]), tau=p.tau, gamma=v["gamma"],
                    policy_kwargs={"net_arch": net_arch(self._values)}, seed=seed,
                    device="cpu", verbose=0)

    def reset(self, obs: np.ndarray, info: dict) -> None:
        self._noise[:] = 0.0  # the OU process restarts each episode (rllab's reset)

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        import torch

        o = self._scale(obs)
        self._pending = (o,)
        if self._steps < self.params.learning_starts:
            return self.rng.uniform(-1.0, 1.0, size=self._noise.shape).astype(np.float32)
        with torch.no_grad():
            a = self.model.actor(torch.as_tensor(o[None])).numpy()[0]
        theta, sigma = self.params.ou_theta, self._values["exploration_sigma"]
        self._noise += -theta * self._noise + sigma * self.rng.standard_normal(self._noise.shape)
        return np.clip(a + self._noise, -1.0, 1.0).astype(np.float32)

    def observe(self, obs, action, reward, terminated, truncated, info) -> None:
        (o,) = self._pending
        done = bool(terminated or truncated)
        r = float(reward) * self._values["reward_scale"]
        self.model.replay_buffer.add(
            o[None], self._scale(obs)[None], np.asarray(action, dtype=np.float32)[None],
            np.array([r], dtype=np.float32), np.array([done]),
            [{"TimeLimit.truncated": bool(truncated and not terminated)}])
        self._steps += 1
        self.model.num_timesteps += 1
        if self._steps > self.params.learning_starts:  # as stable-baselines3: strictly after
            self.model.train(gradient_steps=1, batch_size=int(self._values["batch_size"]))

    def _extra_state(self) -> dict:
        return {"noise": self._noise.tolist(), "steps": self._steps}

    def _load_extra(self, extra: dict) -> None:
        self._noise[:] = extra["noise"]
        self._steps = int(extra["steps"])
