"""Soft Q-learning (taskforge.agents.soft_q): its math, a short run on DXL-Reacher through
TimedEnv, checkpoints, hyper-parameter resolution; and (slow) that it learns."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from taskforge import search
from taskforge.agents import soft_q
from taskforge.agents.soft_q import SoftQ, rbf_kernel, soft_value, svgd_direction
from taskforge.config import load_task
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError
from taskforge.params import build_params
from taskforge.run import agent_spec

#: a small, fast agent: learning after 64 transitions, one gradient step of 16 per env step
SMALL = {"batch_size": 16, "hidden_layers": 2, "hidden_size": 32, "learning_starts": 64,
         "step_size": 1e-3, "value_n_particles": 8, "kernel_n_particles": 8}


def make(spec, seed=0, **params):
    return SoftQ(build_params(SoftQ.Params, params, "agent"), spec, seed=seed)


@pytest.fixture
def env():
    e = TimedEnv(load_task("dxl_reacher", []))
    yield e
    e.close()


def rollout(env, agent, steps, seed=0):
    """Drive ``agent`` as the run loop does; the actions and the episode returns."""
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info)
    actions, returns, ret = [], [], 0.0
    for _ in range(steps):
        a = agent.act(obs, info)
        assert env.action_space.contains(a)
        obs, reward, term, trunc, info = env.step(a)
        agent.observe(obs, a, reward, term, trunc, info)
        actions.append(a.copy())
        ret += reward
        if term or trunc:
            returns.append(ret)
            ret = 0.0
            obs, info = env.reset()
            agent.reset(obs, info)
    return np.array(actions), returns


def parameters(agent):
    return [p.detach().clone() for m in (agent.qf, agent.qf_target, agent.policy)
            for p in m.parameters()]


def same(ps, qs):
    return len(ps) == len(qs) and all(torch.equal(p, q) for p, q in zip(ps, qs))


# -- the math ------------------------------------------------------------------------------
def test_rbf_kernel_hand_computed():
    xs = torch.tensor([[[0.0], [1.0]]])  # Kx = 2
    ys = torch.tensor([[[0.0], [2.0]]])  # Ky = 2
    # squared distances 0, 4, 1, 1: the 3rd largest (Kx Ky // 2 + 1) is 1; h = 1 / log 2
    kappa, grad = rbf_kernel(xs, ys)
    h = 1.0 / math.log(2.0)
    d2 = torch.tensor([[0.0, 4.0], [1.0, 1.0]])
    assert torch.allclose(kappa[0], torch.exp(-d2 / h))
    diff = torch.tensor([[0.0, -2.0], [1.0, -1.0]])
    assert torch.allclose(grad[0, ..., 0], -2.0 * diff / h * torch.exp(-d2 / h))


def test_rbf_kernel_bandwidth_floor():
    xs = torch.zeros(1, 4, 2)
    kappa, grad = rbf_kernel(xs, xs.clone())
    assert torch.equal(kappa, torch.ones(1, 4, 4))  # h = h_min, not 0
    assert torch.equal(grad, torch.zeros(1, 4, 4, 2))


def test_rbf_kernel_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(1)
    xs = torch.rand(3, 5, 2, generator=g, dtype=torch.float64) * 2 - 1
    ys = torch.rand(3, 4, 2, generator=g, dtype=torch.float64) * 2 - 1
    kappa, grad = rbf_kernel(xs, ys)
    # h is held constant: differentiate exp(-|x - y|^2 / h) at the bandwidth of (xs, ys)
    d2 = ((xs.unsqueeze(-2) - ys.unsqueeze(-3)) ** 2).sum(-1).reshape(3, -1)
    h = torch.topk(d2, 11, dim=-1).values[:, -1] / math.log(5)
    eps = 1e-6
    for i, d in np.ndindex(5, 2):
        step = torch.zeros_like(xs)
        step[:, i, d] = eps

        def k(x, h=h):
            return torch.exp(-((x.unsqueeze(-2) - ys.unsqueeze(-3)) ** 2).sum(-1)
                             / h[:, None, None])

        fd = (k(xs + step) - k(xs - step)) / (2 * eps)
        assert torch.allclose(fd[:, i], grad[:, i, :, d], atol=1e-7)
        assert torch.allclose(k(xs), kappa)


def test_rbf_kernel_gradient_is_autograd_at_fixed_bandwidth():
    xs = torch.tensor([[[0.3, -0.2], [0.1, 0.5], [-0.7, 0.0]]], requires_grad=True)
    ys = torch.tensor([[[0.0, 0.0], [0.4, 0.4]]])
    kappa, grad = rbf_kernel(xs, ys)
    for j in range(2):  # rows of x only enter kappa[:, i, j] through x_i
        (auto,) = torch.autograd.grad(kappa[0, :, j].sum(), xs, retain_graph=True)
        assert torch.allclose(auto[0], grad[0, :, j])


def test_soft_value_of_a_constant_q():
    # log of (1/K) sum exp(c) / U(a) with U = 2^-d: c + d log 2, whatever K
    for d, k in ((1, 16), (3, 5)):
        q = torch.full((4, k), 2.5)
        assert torch.allclose(soft_value(q, d), torch.full((4,), 2.5 + d * math.log(2.0)))


def test_soft_value_converges_to_the_integral():
    # Q(a) = a on [-1, 1]: V = log int exp(a) da = log(e - 1/e)
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 200_000, generator=g, dtype=torch.float64) * 2 - 1
    assert soft_value(a, 1).item() == pytest.approx(math.log(math.e - 1 / math.e), abs=5e-3)


def test_svgd_direction_is_the_stein_operator():
    fixed = torch.tensor([[[0.2], [-0.4], [0.6]]])
    grad_log_p = torch.tensor([[[1.0], [2.0], [-1.0]]])
    updated = torch.tensor([[[0.0], [0.5]]])
    phi = svgd_direction(fixed, grad_log_p, updated)
    kappa, kgrad = rbf_kernel(fixed, updated)
    for i in range(2):
        expect = sum(kappa[0, j, i] * grad_log_p[0, j] + kgrad[0, j, i] for j in range(3)) / 3
        assert torch.allclose(phi[0, i], expect)


def test_import_does_not_import_torch():
    code = ("import sys, taskforge.agents.soft_q, taskforge.registry as r; "
            "r.REGISTRY.get('agent', 'random'); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


# -- training through TimedEnv -------------------------------------------------------------
def test_short_run_trains_and_is_deterministic(env):
    spec = agent_spec(env)
    agent = make(spec, seed=3, **SMALL)
    before = parameters(agent)
    actions, _ = rollout(env, agent, 300, seed=3)
    assert agent._grad_steps == 300 - 64 + 1
    after = parameters(agent)
    assert not any(torch.equal(p, q) for p, q in zip(before, after))
    metrics = agent.pop_metrics()
    assert set(metrics) == {"train/q_loss", "train/svgd_ascent", "train/q_value"}
    assert all(math.isfinite(v) and isinstance(v, float) for v in metrics.values())
    assert agent.pop_metrics() == {}
    # random actions before learning starts, the sampler's after: both in the box
    assert np.abs(actions).max() <= 1.0
    again = make(spec, seed=3, **SMALL)
    actions2, _ = rollout(env, again, 300, seed=3)
    np.testing.assert_array_equal(actions, actions2)
    assert same(after, parameters(again))
    other = make(spec, seed=4, **SMALL)
    assert not np.array_equal(actions, rollout(env, other, 300, seed=3)[0])


def test_terminal_transitions_do_not_bootstrap(env):
    agent = make(agent_spec(env), **SMALL, gamma=0.9, reward_scale=2.0)
    obs, _ = env.reset(seed=0)
    agent.reset(obs, {})
    agent.act(obs, {})
    agent.observe(obs, np.zeros(1, np.float32), -1.0, True, False, {})
    agent.act(obs, {})
    agent.observe(obs, np.zeros(1, np.float32), -1.0, False, True, {})
    assert agent.buffer.data["terminated"][:2].tolist() == [1.0, 0.0]
    b = {k: torch.from_numpy(v[:2]) for k, v in agent.buffer.data.items()}
    # Q' = 0 makes V(s') = d log 2 exactly: the target is 2 r (+ 0.9 log 2 unless terminal)
    for p in agent.qf_target.parameters():
        p.data.zero_()
    with torch.no_grad():
        q = agent.qf(torch.cat([b["obs"], b["action"]], dim=-1))[:, 0]
    loss, _ = agent._q_loss(b)
    targets = torch.tensor([-2.0, -2.0 + 0.9 * math.log(2.0)])
    assert loss.item() == pytest.approx(0.5 * ((targets - q) ** 2).mean().item(), rel=1e-5)


def test_save_load_continues_identically(env, tmp_path):
    spec = agent_spec(env)
    agent = make(spec, seed=1, **SMALL, buffer_size=200)  # the ring buffer wraps
    rollout(env, agent, 250, seed=1)
    agent.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.pt", "buffer.npz", "rng.json"]
    state = torch.load(tmp_path / "agent.pt", weights_only=True)
    assert state["counters"]["steps"] == 250
    fresh = make(spec, seed=99, **SMALL, buffer_size=200)
    fresh.load(tmp_path)
    assert same(parameters(agent), parameters(fresh))
    # the same next transitions: identical actions, identical parameters
    a1, _ = rollout(env, agent, 120, seed=5)
    a2, _ = rollout(env, fresh, 120, seed=5)
    np.testing.assert_array_equal(a1, a2)
    assert same(parameters(agent), parameters(fresh))
    assert agent.pop_metrics() == fresh.pop_metrics()


def test_save_load_before_learning_starts(env, tmp_path):
    spec = agent_spec(env)
    agent = make(spec, seed=2, **SMALL)
    rollout(env, agent, 30, seed=2)
    agent.save(tmp_path)
    fresh = make(spec, seed=7, **SMALL)
    fresh.load(tmp_path)
    a1, _ = rollout(env, agent, 100, seed=8)
    a2, _ = rollout(env, fresh, 100, seed=8)
    np.testing.assert_array_equal(a1, a2)
    assert same(parameters(agent), parameters(fresh))


def test_load_refuses_another_buffer_size(env, tmp_path):
    spec = agent_spec(env)
    make(spec, **SMALL).save(tmp_path)
    with pytest.raises(ConfigError, match=r"agent\.buffer_size"):
        make(spec, **SMALL, buffer_size=500).load(tmp_path)


def test_building_leaves_the_global_torch_rng_alone(env):
    torch.manual_seed(123)
    expect = torch.rand(3)
    torch.manual_seed(123)
    make(agent_spec(env), **SMALL)
    assert torch.equal(torch.rand(3), expect)


# -- hyper-parameters ----------------------------------------------------------------------
def test_paper_config_zero_and_an_explicit_override(env):
    spec = agent_spec(env)
    study = search.paper_configs("Soft-Q", n=spec.episode_steps)[0]
    agent = make(spec, paper_config=0)
    hp = agent.hyperparameters()
    assert hp == {k: study[k] for k in ("batch_size", "step_size", "epochs", "reward_scale",
                                        "hidden_layers", "hidden_size", "gamma")}
    assert hp["batch_size"] == 8 and hp["hidden_layers"] == 4 and hp["hidden_size"] == 128
    assert agent.configuration() == "paper-00"
    assert agent.qf_opt.param_groups[0]["lr"] == study["step_size"]
    assert len([m for m in agent.qf if isinstance(m, torch.nn.Linear)]) == 5
    over = make(spec, paper_config=0, batch_size=64)
    assert over.hyperparameters() == {**hp, "batch_size": 64}
    assert over.configuration().startswith("paper-00+")


def test_defaults(env):
    agent = make(agent_spec(env))
    assert agent.hyperparameters() == {"batch_size": 128, "step_size": 3e-4, "epochs": 1,
                                       "reward_scale": 10.0, "hidden_layers": 2,
                                       "hidden_size": 128, "gamma": 0.99}
    assert agent.configuration() == "default"
    assert agent._start == 1000
    assert make(agent_spec(env), learning_starts=0, batch_size=32)._start == 32


@pytest.mark.parametrize(("params", "path"), [
    ({"kernel_update_ratio": 0.95}, "agent.kernel_update_ratio"),  # 1 fixed particle
    ({"kernel_update_ratio": 0.05}, "agent.kernel_update_ratio"),  # no updated particle
    ({"kernel_update_ratio": 1.0}, "agent.kernel_update_ratio"),
    ({"kernel_n_particles": 2}, "agent.kernel_n_particles"),
    ({"value_n_particles": 0}, "agent.value_n_particles"),
    ({"td_target_update_interval": 0}, "agent.td_target_update_interval"),
    ({"reward_scale": -1.0}, "agent.reward_scale"),
    ({"epochs": 1.5}, "agent.epochs"),
    ({"step_size": 0}, "agent.step_size"),
    ({"bogus": 1}, "agent.bogus"),
    ({"gamma": 0.9, "c_gamma": 2.0}, "agent.gamma"),
    ({"buffer_size": 100}, "agent.buffer_size"),  # below learning_starts
    ({"buffer_size": 100, "learning_starts": 0}, "agent.buffer_size"),  # below batch 128
])
def test_bad_params_name_their_key(env, params, path):
    with pytest.raises(ConfigError) as err:
        make(agent_spec(env), **params)
    assert err.value.path == path


def test_yaml_leaves_the_study_values_unset():
    from importlib import resources

    from omegaconf import OmegaConf

    text = resources.files("taskforge.conf").joinpath("agent/soft_q.yaml").read_text()
    cfg = OmegaConf.to_container(OmegaConf.create(text))
    assert cfg.pop("type") == "soft_q"
    params = build_params(SoftQ.Params, cfg, "agent")
    assert params.batch_size is None and params.step_size is None
    assert soft_q.SoftQ.algorithm == "Soft-Q" and soft_q.SoftQ.learns


def test_check_sees_a_hyperparameter_contradiction():
    from taskforge.config import load_config
    from taskforge.run import prepare

    with pytest.raises(ConfigError, match=r"agent\.gamma"):
        prepare(load_config(["agent=soft_q", "agent.gamma=0.9", "agent.c_gamma=2.0"]))


# -- learning (slow) -----------------------------------------------------------------------
@pytest.mark.slow
def test_learns_dxl_reacher(env):
    """15,000 steps with the defaults: the last 20 episodes beat random actions (about -34
    per 50-step episode) by a wide margin (the scripted PID gets about -5.7)."""
    agent = make(agent_spec(env), seed=0)
    _, returns = rollout(env, agent, 15_000, seed=0)
    assert np.mean(returns[-20:]) > -15.0

