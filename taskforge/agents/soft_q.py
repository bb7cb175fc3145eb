"""Soft Q-learning (Haarnoja, Tang, Abbeel, Levine 2017, "Reinforcement Learning with Deep
Energy-Based Policies"), written here in torch: no maintained library ships it (the authors'
``haarnoja/softqlearning`` is TensorFlow 1 on rllab/garage and unmaintained; stable-baselines3,
rllib, tianshou... have SAC, not SQL). This follows the authors' code:

* **soft Q-function** ``Q(s, a)``: an MLP on ``[s, a]`` (ReLU, Xavier-uniform weights, zero
  biases), trained on ``0.5 mean (y - Q(s, a))^2`` with
  ``y = reward_scale r + gamma (1 - terminated) V(s')``; the entropy weight alpha is 1, so
  ``reward_scale`` sets the temperature. Time-limit truncations bootstrap.
* **soft value** by importance sampling with a uniform proposal over the action box [-1, 1]^d:
  ``V(s') = logsumexp_k Q'(s', a_k) - log K + d log 2`` with ``K = value_n_particles`` uniform
  actions (one set shared by the minibatch, as in the authors' code) and ``Q'`` the target
  network, a hard copy of ``Q`` every ``td_target_update_interval`` gradient steps.
* **sampling network** ``a = tanh(f(s, xi))``, ``xi ~ N(0, I_d)``, trained by amortized SVGD:
  ``kernel_n_particles`` actions per state are split into ``n_fixed`` and
  ``n_updated = int(K kernel_update_ratio)``; the updated ones move along
  ``phi(a_i) = mean_j [k(a_j, a_i) grad_a log p(a_j) + grad_{a_j} k(a_j, a_i)]`` with
  ``log p(a) = Q(s, a) + sum log(1 - a^2 + 1e-6)`` (the tanh's change of variables), and
  ``phi`` is back-propagated through the network (the loss ``-sum(a_i phi(a_i))``).
  ``k`` is the RBF kernel ``exp(-|x - y|^2 / h)`` with the median heuristic
  ``h = max(median |x - y|^2 / log n_fixed, 1e-3)``.
* both networks: Adam with the study's ``step_size``; ``epochs`` gradient steps per
  environment step once the replay buffer holds ``max(learning_starts, batch_size)``
  transitions, done inside :meth:`SoftQ.observe`; before that, uniform random actions. On one
  CPU thread that is about 7 ms per environment step with the defaults, but up to tens of ms
  with the study's larger configurations (``paper_config: 16``, 2 epochs of 4 x 128: about
  28 ms), which a wall-clock run's 40 ms DXL cycle must absorb.

The Q and sampler updates of one gradient step are computed from the same Q (the authors run
both training ops in one session call), then applied. Departures from the authors' code: the
target copy counts gradient steps (theirs counts environment steps; the same with ``epochs``
1), the first layer is one matrix over ``[s, a]`` (theirs one per input, so their Xavier
scale differs slightly), and acting before ``learning_starts`` is uniform random (theirs
samples the untrained network).

Importing this module does not import torch (the registry imports agent modules on every
lookup); torch is imported when an agent is built.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from taskforge.agents.base import Agent, AgentSpec
from taskforge.agents.learning import (
    ObsScaler,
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

if TYPE_CHECKING:
    import torch

#: inside the log of the tanh correction, as in the authors' code
SQUASH_EPS = 1e-6
#: smallest kernel bandwidth (``h_min`` of the authors' kernel)
H_MIN = 1e-3
#: bumped when the checkpoint layout changes
CHECKPOINT_VERSION = 1
BUFFER_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


@dataclass(frozen=True)
class SoftQParams(StudyParams):
    """Soft Q-learning: the study's hyper-parameters (None: from the configuration, else the
    default of :data:`taskforge.agents.learning.DEFAULTS`) and the algorithm's own settings."""

    step_size: float | None = param(None, gt=0.0,
                                    doc="Adam learning rate of the Q-function and the sampler")
    epochs: int | None = param(None, ge=1, doc="gradient steps per environment step")
    reward_scale: float | None = param(None, gt=0.0,
                                       doc="rewards x this (the entropy weight alpha is 1)")
    buffer_size: int = param(1_000_000, ge=1, doc="replay buffer capacity, transitions")
    learning_starts: int = param(1000, ge=0,
                                 doc="transitions before training (at least batch_size)")
    value_n_particles: int = param(16, ge=1, doc="uniform actions of the soft value estimate")
    kernel_n_particles: int = param(16, ge=3, doc="sampler actions per state in SVGD")
    kernel_update_ratio: float = param(0.5, gt=0.0, lt=1.0,
                                       doc="share of the SVGD particles that are updated")
    td_target_update_interval: int = param(1, ge=1,
                                           doc="gradient steps between target-network copies")

    def __post_init__(self) -> None:
        # checked here, so that ``taskforge check`` (which builds params, not agents) sees it
        svgd_split(self.kernel_n_particles, self.kernel_update_ratio, "agent")
        check_capacity(self.buffer_size, max(self.learning_starts, self.batch_size or 0),
                       "agent")


def svgd_split(n_particles: int, ratio: float, path: str) -> tuple[int, int]:
    """``(n_fixed, n_updated)`` as the authors split them; ConfigError unless there are at
    least two fixed particles (the bandwidth divides by ``log n_fixed``) and one updated."""
    n_updated = int(n_particles * ratio)
    n_fixed = n_particles - n_updated
    if n_updated < 1 or n_fixed < 2:
        raise ConfigError(f"{path}.kernel_update_ratio",
                          f"a ratio leaving >= 2 fixed and >= 1 updated of the "
                          f"{n_particles} kernel particles (int({n_particles} x ratio) updated)",
                          ratio)
    return n_fixed, n_updated


def check_capacity(buffer_size: int, start: int, path: str) -> None:
    """ConfigError unless the buffer can hold the ``start`` transitions learning waits for."""
    if start > buffer_size:
        raise ConfigError(f"{path}.buffer_size",
                          f"a capacity >= max(learning_starts, batch_size) = {start}", buffer_size)


# -- the math, on tensors --------------------------------------------------------------------
def rbf_kernel(xs: torch.Tensor, ys: torch.Tensor,
               h_min: float = H_MIN) -> tuple[torch.Tensor, torch.Tensor]:
    """RBF kernel with the median-heuristic bandwidth, as the authors'
    ``adaptive_isotropic_gaussian_kernel``.

    ``xs``: ``(..., Kx, D)``, ``ys``: ``(..., Ky, D)``. Returns ``kappa`` ``(..., Kx, Ky)``,
    ``exp(-|x_i - y_j|^2 / h)``, and its gradient with respect to ``xs``, ``(..., Kx, Ky, D)``.
    ``h = max(m / log Kx, h_min)`` per leading index, ``m`` the ``(Kx Ky // 2 + 1)``-th largest
    squared distance (the median for odd ``Kx Ky``), held constant (no gradient).
    """
    import torch

    kx, ky = xs.shape[-2], ys.shape[-2]
    diff = xs.unsqueeze(-2) - ys.unsqueeze(-3)  # ... x Kx x Ky x D
    dist_sq = (diff**2).sum(-1)  # ... x Kx x Ky
    flat = dist_sq.reshape(*dist_sq.shape[:-2], kx * ky)
    median_sq = torch.topk(flat, kx * ky // 2 + 1, dim=-1).values[..., -1]
    h = torch.clamp(median_sq / math.log(kx), min=h_min).detach()
    kappa = torch.exp(-dist_sq / h[..., None, None])
    grad = -2.0 * diff / h[..., None, None, None] * kappa.unsqueeze(-1)
    return kappa, grad


def soft_value(q_values: torch.Tensor, action_dim: int) -> torch.Tensor:
    """``V = log E_{a ~ U[-1,1]^d} [exp Q(a)] / U(a)`` estimated from ``q_values``
    ``(..., K)`` at K uniform actions: ``logsumexp_k Q_k - log K + d log 2``."""
    import torch

    k = q_values.shape[-1]
    return torch.logsumexp(q_values, dim=-1) - math.log(k) + action_dim * math.log(2.0)


def svgd_direction(fixed: torch.Tensor, grad_log_p: torch.Tensor,
                   updated: torch.Tensor) -> torch.Tensor:
    """The Stein variational direction at each updated particle, ``(B, n_updated, d)``:
    ``phi(y_i) = mean_j [k(x_j, y_i) grad log p(x_j) + grad_{x_j} k(x_j, y_i)]`` over the
    fixed particles ``x_j`` (``fixed`` and ``grad_log_p``: ``(B, n_fixed, d)``)."""
    kappa, kappa_grad = rbf_kernel(fixed, updated)
    return (kappa.unsqueeze(-1) * grad_log_p.unsqueeze(2) + kappa_grad).mean(dim=1)


def mlp(n_in: int, n_out: int, hidden: list[int]) -> torch.nn.Sequential:
    """``n_in -> hidden (ReLU) -> n_out``, Xavier-uniform weights and zero biases (the
    authors' initialization)."""
    from torch import nn

    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(n_in, size), nn.ReLU()]
        n_in = size
    layers.append(nn.Linear(n_in, n_out))
    for layer in layers:
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


def _pair(obs: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``[obs, other]`` with ``obs`` ``(B, n)`` broadcast over the particles of ``other``
    ``(B or 1, K, m)``: ``(B, K, n + m)``."""
    import torch

    b, k = obs.shape[0], other.shape[1]
    return torch.cat([obs.unsqueeze(1).expand(b, k, -1), other.expand(b, k, -1)], dim=-1)


# -- the replay buffer -----------------------------------------------------------------------
class ReplayBuffer:
    """A numpy ring buffer of transitions (observations already scaled).

    Not stable-baselines3's ``ReplayBuffer``: that one samples with numpy's global RNG and
    stores timeouts apart from dones; this one samples with the agent's own generator (so a
    checkpoint restores the sampling exactly, without global state) and stores only what the
    soft Bellman target needs."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int):
        self.capacity = capacity
        self.pos = 0
        self.size = 0
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, action_dim), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "terminated": np.zeros(capacity, np.float32),
        }

    def add(self, **transition: Any) -> None:
        for key, value in transition.items():
            self.data[key][self.pos] = value
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        """``n`` transitions drawn uniformly, with replacement, from the filled part."""
        idx = rng.integers(0, self.size, size=n)
        return {k: v[idx] for k, v in self.data.items()}

    def filled(self) -> dict[str, np.ndarray]:
        return {k: v[: self.size] for k, v in self.data.items()}

    def restore(self, arrays: dict[str, np.ndarray], pos: int) -> None:
        size = len(arrays["reward"])
        for key in BUFFER_FIELDS:
            self.data[key][:size] = arrays[key]
        self.size, self.pos = size, pos


# -- the agent -------------------------------------------------------------------------------
@register("agent", "soft_q")
class SoftQ(Agent):
    """Soft Q-learning (Haarnoja et al. 2017): soft Q-function and an amortized-SVGD sampling
    network, trained off-policy inside ``observe``."""

    Params = SoftQParams
    algorithm = "Soft-Q"
    learns = True

    def __init__(self, params: SoftQParams, spec: AgentSpec, *, seed: int,
                 path: str = "agent"):
        super().__init__(params, spec, seed=seed, path=path)
        self._path = path
        self._values, self._label = self.validate(params, spec, path)
        self._n_fixed, self._n_updated = svgd_split(params.kernel_n_particles,
                                                   params.kernel_update_ratio, path)
        self._start = max(params.learning_starts, int(self._values["batch_size"]))
        self._scale = ObsScaler(spec.observation_space, params.normalize_obs)
        self._obs_dim = int(np.prod(spec.observation_space.shape))
        self._act_dim = int(np.prod(spec.action_space.shape))
        self.buffer = ReplayBuffer(params.buffer_size, self._obs_dim, self._act_dim)
        self._obs: np.ndarray | None = None
        self._steps = 0
        self._grad_steps = 0
        self._metrics = np.zeros(4)  # sums of q loss, svgd ascent, q value; count
        torch_threads(params.threads)
        self._build(seed)

    @classmethod
    def validate(cls, params: SoftQParams, spec: AgentSpec, path: str = "agent"):
        """Resolve the hyper-parameters and check the buffer holds a first minibatch; returns
        (values, label)."""
        values, label = resolve_hyperparameters("Soft-Q", params, spec, path)
        svgd_split(params.kernel_n_particles, params.kernel_update_ratio, path)
        check_capacity(params.buffer_size, max(params.learning_starts,
                                               int(values["batch_size"])), path)
        return values, label

    def _build(self, seed: int) -> None:
        import torch

        hidden = net_arch(self._values)
        with torch.random.fork_rng(devices=[]):  # seeded init, global RNG left as it was
            torch.manual_seed(seed)
            self.qf = mlp(self._obs_dim + self._act_dim, 1, hidden)
            self.policy = torch.nn.Sequential(mlp(self._obs_dim + self._act_dim,
                                                  self._act_dim, hidden), torch.nn.Tanh())
            self.qf_target = mlp(self._obs_dim + self._act_dim, 1, hidden)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        lr = float(self._values["step_size"])
        self.qf_opt = torch.optim.Adam(self.qf.parameters(), lr=lr)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=lr)
        act_seed, train_seed = np.random.SeedSequence(seed).generate_state(2)
        self.act_gen = torch.Generator().manual_seed(int(act_seed))
        self.train_gen = torch.Generator().manual_seed(int(train_seed))

    # -- acting ------------------------------------------------------------------------------
    def reset(self, obs: np.ndarray, info: dict) -> None:
        self._obs = self._scale(obs)

    @property
    def learning(self) -> bool:
        """The buffer holds enough transitions: act with the sampler, train each step."""
        return self.buffer.size >= self._start

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        """One sample of the sampling network (uniform random before learning starts)."""
        self._obs = x = self._scale(obs)
        shape = self.spec.action_space.shape
        if not self.learning:
            return self.rng.uniform(-1.0, 1.0, size=shape).astype(np.float32)
        import torch

        with torch.no_grad():
            noise = torch.randn((1, self._act_dim), generator=self.act_gen)
            a = self.policy(torch.cat([torch.from_numpy(x)[None], noise], dim=-1))[0]
        return np.clip(a.numpy(), -1.0, 1.0).astype(np.float32).reshape(shape)

    def observe(self, obs, action, reward, terminated, truncated, info) -> None:
        """Store the transition from the last observation :meth:`act` saw; then, once learning,
        ``epochs`` gradient steps. ``terminated`` transitions do not bootstrap; ``truncated``
        ones (time limit) do."""
        if self._obs is None:
            raise RuntimeError("SoftQ.observe before act: no observation to start from")
        self.buffer.add(obs=self._obs, action=np.clip(np.ravel(action), -1.0, 1.0),
                        reward=float(reward), next_obs=self._scale(obs),
                        terminated=float(bool(terminated)))
        self._steps += 1
        if self.learning:
            for _ in range(int(self._values["epochs"])):
                self.train_step()

    # -- learning ----------------------------------------------------------------------------
    def train_step(self) -> None:
        """One gradient step of the Q-function and of the sampler on one minibatch."""
        import torch

        batch = {k: torch.from_numpy(v) for k, v in
                 self.buffer.sample(self.rng, int(self._values["batch_size"])).items()}
        q_loss, q_mean = self._q_loss(batch)
        policy_loss, ascent = self._svgd_loss(batch["obs"])
        self.qf_opt.zero_grad()
        q_loss.backward()
        self.qf_opt.step()
        self.policy_opt.zero_grad()
        policy_loss.backward()
        self.policy_opt.step()
        self._grad_steps += 1
        if self._grad_steps % self.params.td_target_update_interval == 0:
            self.qf_target.load_state_dict(self.qf.state_dict())
        self._metrics += (q_loss.item(), ascent, q_mean, 1.0)

    def _q_loss(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, float]:
        import torch

        v = self._values
        with torch.no_grad():
            uniform = torch.rand((1, self.params.value_n_particles, self._act_dim),
                                 generator=self.train_gen) * 2.0 - 1.0
            q_next = self.qf_target(_pair(b["next_obs"], uniform))[..., 0]
            target = (float(v["reward_scale"]) * b["reward"] + (1.0 - b["terminated"])
                      * float(v["gamma"]) * soft_value(q_next, self._act_dim))
        q = self.qf(torch.cat([b["obs"], b["action"]], dim=-1))[..., 0]
        return 0.5 * ((target - q) ** 2).mean(), float(q.detach().mean())

    def _svgd_loss(self, obs: torch.Tensor) -> tuple[torch.Tensor, float]:
        """The sampler's surrogate loss, whose gradient is minus the SVGD direction
        back-propagated through the network; and the direction's mean norm."""
        import torch

        latents = torch.randn((obs.shape[0], self.params.kernel_n_particles, self._act_dim),
                              generator=self.train_gen)
        with torch.no_grad():  # the fixed particles carry no gradient to the sampler
            fixed = self.policy(_pair(obs, latents[:, : self._n_fixed]))
        fixed.requires_grad_(True)
        updated = self.policy(_pair(obs, latents[:, self._n_fixed :]))
        log_p = (self.qf(_pair(obs, fixed))[..., 0]
                 + torch.log(1.0 - fixed**2 + SQUASH_EPS).sum(-1))
        (grad_log_p,) = torch.autograd.grad(log_p.sum(), fixed)
        phi = svgd_direction(fixed.detach(), grad_log_p, updated.detach())
        return -(updated * phi).sum(), float(phi.norm(dim=-1).mean())

    # -- learner hooks -----------------------------------------------------------------------
    def hyperparameters(self) -> dict[str, Any]:
        return dict(self._values)

    def configuration(self) -> str | None:
        return self._label

    def pop_metrics(self) -> dict[str, float]:
        """Means since the last call of the Q loss, of the SVGD direction's norm (the sampler's
        ascent step per particle) and of Q on the minibatch; empty when nothing trained."""
        q_loss, ascent, q_mean, n = self._metrics
        self._metrics = np.zeros(4)
        if n == 0:
            return {}
        return {"train/q_loss": float(q_loss / n), "train/svgd_ascent": float(ascent / n),
                "train/q_value": float(q_mean / n)}

    def save(self, directory: Path) -> None:
        """``agent.pt`` (weights, optimizers, torch generator states, counters),
        ``buffer.npz`` (the buffer's filled part) and ``rng.json`` (numpy generator)."""
        directory = Path(directory)
        save_torch({
            "version": CHECKPOINT_VERSION,
            "qf": self.qf.state_dict(), "qf_target": self.qf_target.state_dict(),
            "policy": self.policy.state_dict(),
            "qf_opt": self.qf_opt.state_dict(), "policy_opt": self.policy_opt.state_dict(),
            "act_gen": self.act_gen.get_state(), "train_gen": self.train_gen.get_state(),
            "counters": {"steps": self._steps, "grad_steps": self._grad_steps,
                         "buffer_pos": self.buffer.pos, "buffer_capacity": self.buffer.capacity},
            "metrics": [float(m) for m in self._metrics],
        }, directory / "agent.pt")
        save_arrays(self.buffer.filled(), directory / "buffer.npz")
        last = None if self._obs is None else self._obs.tolist()
        (directory / "rng.json").write_text(json.dumps(
            {"rng": generator_state(self.rng), "last_obs": last}))

    def load(self, directory: Path) -> None:
        """Restore what :meth:`save` wrote (``weights_only`` torch load, npz without pickle)."""
        directory = Path(directory)
        state = load_torch(directory / "agent.pt")
        counters = state["counters"]
        if counters["buffer_capacity"] != self.buffer.capacity:
            raise ConfigError(f"{self._path}.buffer_size",
                              f"the checkpoint's buffer_size {counters['buffer_capacity']}",
                              self.buffer.capacity)
        for name in ("qf", "qf_target", "policy", "qf_opt", "policy_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.act_gen.set_state(state["act_gen"])
        self.train_gen.set_state(state["train_gen"])
        self._steps, self._grad_steps = counters["steps"], counters["grad_steps"]
        self._metrics = np.asarray(state["metrics"], dtype=np.float64)
        self.buffer.restore(load_arrays(directory / "buffer.npz"), counters["buffer_pos"])
        extra = json.loads((directory / "rng.json").read_text())
        set_generator_state(self.rng, extra["rng"])
        last = extra["last_obs"]
        self._obs = None if last is None else np.asarray(last, dtype=np.float32)
