"""PPO, TRPO and DDPG: the study's names mapped to the libraries, training through the run loop,
checkpoints that restore the whole agent."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from taskforge import search
from taskforge.agents import sb3
from taskforge.agents.learning import drawn_units, resolve_hyperparameters
from taskforge.checkpoint import latest_checkpoint
from taskforge.config import load_config, load_task
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError
from taskforge.params import build_params
from taskforge.run import agent_spec, execute, prepare


@pytest.fixture(scope="module")
def spec():
    env = TimedEnv(load_task("dxl_reacher", []))
    yield agent_spec(env)
    env.close()


def make(cls, spec, seed=0, **cfg):
    return cls(build_params(cls.Params, cfg, "agent"), spec, seed=seed)


# -- hyper-parameter mapping ------------------------------------------------------------------
def test_paper_config_gives_the_studys_values_mapped_to_the_task(spec):
    row = json.loads(search.resources.files("taskforge.conf").joinpath(
        "search/paper_search_configs.json").read_text())["PPO"][0]
    params = build_params(sb3.PPOParams, {"paper_config": 0}, "agent")
    values, label = resolve_hyperparameters("PPO", params, spec)
    assert label == "paper-00"
    for k in ("batch_size", "step_size", "opt_batch_size", "hidden_layers", "hidden_size"):
        assert values[k] == row[k]
    assert spec.episode_steps == 50
    assert values["gamma"] == pytest.approx(search.discount(row["u_gamma"], 50))
    assert values["lambda"] == pytest.approx(search.discount(row["u_lambda"], 50))


def test_explicit_values_override_the_configuration(spec):
    params = build_params(sb3.PPOParams, {"paper_config": 0, "batch_size": 4096}, "agent")
    values, label = resolve_hyperparameters("PPO", params, spec)
    assert values["batch_size"] == 4096 and label.startswith("paper-00+")


@pytest.mark.parametrize(("form", "value", "gamma"), [
    ("gamma", 0.97, 0.97),
    ("c_gamma", 2.0, 1 - 1 / (2.0 * 50)),
    ("u_gamma", 0.0, 1 - 1 / 10),  # c at its lowest, 10 / N: gamma = 1 - 1/10
    ("u_gamma", 1.0, 1 - 1 / (10**1.5 * 50)),
])
def test_gamma_in_each_of_its_three_forms(spec, form, value, gamma):
    params = build_params(sb3.DDPGParams, {form: value}, "agent")
    values, _ = resolve_hyperparameters("DDPG", params, spec)
    assert values["gamma"] == pytest.approx(gamma)


def test_two_forms_of_one_discount_are_refused(spec):
    params = build_params(sb3.PPOParams, {"gamma": 0.9, "u_gamma": 0.5}, "agent")
    with pytest.raises(ConfigError, match=r"^agent\.u_gamma: expected one of gamma, c_gamma, "):
        resolve_hyperparameters("PPO", params, spec)


def test_paper_config_and_search_draw_together_are_refused(spec):
    params = build_params(sb3.TRPOParams, {"paper_config": 1, "search_draw": 2}, "agent")
    with pytest.raises(ConfigError, match=r"^agent\.search_draw: expected either"):
        resolve_hyperparameters("TRPO", params, spec)


def test_search_draw_is_the_seeded_random_search_under_the_weight_cap(spec):
    params = build_params(sb3.TRPOParams, {"search_draw": 3, "search_seed": 7}, "agent")
    values, label = resolve_hyperparameters("TRPO", params, spec)
    assert label == "draw-s7-003"
    expected = search.to_params("TRPO", drawn_units("TRPO", 7, 3), n=50, n_in=4, n_out=1)
    assert values == {k: expected[k] for k in values}
    assert search.network_weights(values["hidden_layers"], values["hidden_size"], 4, 1) \
        <= search.MAX_WEIGHTS


def test_ppo_minibatch_larger_than_the_batch_is_refused(spec):
    with pytest.raises(ConfigError, match=r"^agent\.opt_batch_size: expected at most "
                       r"batch_size \(256\)"):
        make(sb3.PPOAgent, spec, batch_size=256, opt_batch_size=512)


def test_ddpg_learning_starts_below_the_batch_is_refused(spec):
    with pytest.raises(ConfigError, match=r"^agent\.learning_starts"):
        make(sb3.DDPGAgent, spec, batch_size=256, learning_starts=100)


def test_library_arguments_follow_the_study_names(spec):
    ppo = make(sb3.PPOAgent, spec, batch_size=512, opt_batch_size=32, step_size=1e-4,
               hidden_layers=3, hidden_size=16, gamma=0.95, lam=0.9)
    m = ppo.model
    assert (m.n_steps, m.batch_size, m.gamma, m.gae_lambda) == (512, 32, 0.95, 0.9)
    assert m.learning_rate == 1e-4
    linear = [x for x in m.policy.mlp_extractor.policy_net if isinstance(x, torch.nn.Linear)]
    assert [x.out_features for x in linear] == [16, 16, 16]
    trpo = make(sb3.TRPOAgent, spec, batch_size=1024, delta_kl=0.05, vf_step_size=2e-4)
    assert (trpo.model.n_steps, trpo.model.target_kl, trpo.model.learning_rate) == \
        (1024, 0.05, 2e-4)
    ddpg = make(sb3.DDPGAgent, spec, batch_size=32, step_size=5e-4, reward_scale=0.5)
    assert (ddpg.model.batch_size, ddpg.model.learning_rate, ddpg.model.tau) == \
        (32, 5e-4, 0.001)


def test_observations_are_scaled_to_the_unit_box(spec):
    agent = make(sb3.PPOAgent, spec)
    high = spec.observation_space.high
    assert np.allclose(agent._scale(high), 1.0)
    assert np.allclose(agent._scale(spec.observation_space.low), -1.0)


# -- training through the run loop, checkpoints -------------------------------------------------
def train(tmp_path, agent, *overrides, steps=600):
    prep = prepare(load_config([
        "task=dxl_reacher", f"agent={agent}", f"steps={steps}", "seed=1", "progress=false",
        "tensorboard=false", "checkpoint_every=300", *overrides]))
    return prep, execute(prep, tmp_path)


SHORT = {
    "ppo": ["agent.batch_size=256", "agent.opt_batch_size=64", "agent.n_epochs=2"],
    "trpo": ["agent.batch_size=256"],
    "ddpg": ["agent.learning_starts=100", "agent.batch_size=32"],
}


@pytest.mark.parametrize("name", sorted(SHORT))
def test_each_agent_trains_and_its_checkpoint_restores_it(tmp_path, name):
    prep, summary = train(tmp_path, name, *SHORT[name])
    assert summary["status"] == "completed" and summary["episodes"] == 12
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["algorithm"] == {"ppo": "PPO", "trpo": "TRPO", "ddpg": "DDPG"}[name]
    assert meta["learns"] and meta["total_steps"] == 600
    path, counters = latest_checkpoint(tmp_path)
    assert (counters.steps, counters.episodes) == (600, 12)
    fresh = prep.agent_cls(prep.agent_params, _spec(), seed=99)
    before = _flat(fresh)
    fresh.load(path / "agent")
    after = _flat(fresh)
    assert not torch.equal(before, after)  # trained weights, not the fresh initialization
    again = prep.agent_cls(prep.agent_params, _spec(), seed=5)
    again.load(path / "agent")
    assert torch.equal(_flat(again), after)
    obs = np.zeros(4, dtype=np.float32)
    torch.manual_seed(0)
    a1 = fresh.act(obs, {})
    torch.manual_seed(0)
    a2 = again.act(obs, {})
    assert np.array_equal(a1, a2)


def test_updates_pause_the_run_and_are_logged(tmp_path):
    train(tmp_path, "ppo", *SHORT["ppo"])
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["pauses"] == 600 // 256
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["pauses"]["count"] == 2 and timing["pauses"]["max_s"] > 0
    log = (tmp_path / "run.log").read_text()
    assert "learning update 1: robot held " in log and "(step 256)" in log


def test_the_same_seed_gives_the_same_episodes_csv(tmp_path):
    train(tmp_path / "a", "ppo", *SHORT["ppo"])
    train(tmp_path / "b", "ppo", *SHORT["ppo"])
    a = (tmp_path / "a" / "episodes.csv").read_bytes()
    assert a == (tmp_path / "b" / "episodes.csv").read_bytes()
    assert a.count(b"\n") == 13


def test_tensorboard_events_are_written(tmp_path):
    train(tmp_path, "ppo", *SHORT["ppo"], "tensorboard=true", steps=300)
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"episode/return", "episode/length", "pauses/duration_s",
            "train/value_loss"} <= tags
    assert len(acc.Scalars("episode/return")) == 6


def test_checkpoints_load_without_unpickling_code(tmp_path):
    train(tmp_path, "ddpg", *SHORT["ddpg"], steps=300)
    path, _ = latest_checkpoint(tmp_path)
    state = torch.load(path / "agent" / "agent.pt", weights_only=True)
    assert "parameters" in state
    with np.load(path / "agent" / "buffer.npz", allow_pickle=False) as data:
        assert len(data["observations"]) == 300


def _spec():
    env = TimedEnv(load_task("dxl_reacher", []))
    try:
        return agent_spec(env)
    finally:
        env.close()


def _flat(agent) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in agent.model.policy.parameters()])


def test_taskforge_check_resolves_the_hyperparameters_before_any_device_opens():
    with pytest.raises(ConfigError, match=r"^agent\.opt_batch_size"):
        prepare(load_config(["agent=ppo", "agent.batch_size=256", "agent.opt_batch_size=512"]))
    with pytest.raises(ConfigError, match=r"^agent\.u_gamma"):
        prepare(load_config(["agent=soft_q", "agent.gamma=0.9", "agent.u_gamma=0.2"]))


LEARNERS = {**SHORT, "soft_q": ["agent.learning_starts=100", "agent.batch_size=32"]}


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_a_run_extended_from_its_checkpoint_equals_one_run_straight_through(tmp_path, name):
    """Everything the agent needs (weights, optimizers, buffers, every RNG) is in the
    checkpoint: stopping at 300 steps and resuming to 600 gives the same episodes."""
    from taskforge.run import resume_config

    train(tmp_path / "whole", name, *LEARNERS[name], steps=600)
    train(tmp_path / "part", name, *LEARNERS[name], steps=300)
    cfg, choices = resume_config(tmp_path / "part", ["steps=600"])
    summary = execute(prepare(cfg, choices), tmp_path / "part", resume=True)
    assert summary["status"] == "completed"
    assert (tmp_path / "part" / "episodes.csv").read_bytes() == \
        (tmp_path / "whole" / "episodes.csv").read_bytes()
