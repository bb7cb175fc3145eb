"""``taskforge run``: one run of an agent on a task, written to its own directory.

The run directory holds:

* ``config.yaml``: the resolved config that rebuilds the run;
* ``run.json``: what the run is (task, agent, algorithm, configuration label, hyper-parameters,
  seed) and how far it got (status ``running``/``completed``/``interrupted``/``failed``,
  episodes, steps, mean return over the whole run (the study's performance), final 10-episode
  mean), replaced atomically as the run goes;
* ``episodes.csv``: one flushed row per finished episode. ``wall_time_s`` is wall time since the
  start (left empty on the simulated clock, so that the same seed gives the same file byte for
  byte), ``sim_time_s`` the runtime clock's time since the first observation;
* ``timing.json``: cycle, lateness, missed-cycle and packet-age statistics, learning-update
  pauses, device counters (of the last segment, for a resumed run);
* ``run.log``: reset messages, episode-ending reasons, pauses, checkpoints, resumes;
* ``tb/``: TensorBoard events (returns, timing, pauses, the agent's losses);
* ``checkpoints/``: see :mod:`taskforge.checkpoint`.

Steps: a run ends at the first episode end at or after ``steps`` (never in the middle of an
episode; a task without a time limit is cut at ``steps`` plus one episode's steps, and that last
episode is logged with reason ``end of run``). SIGINT or SIGTERM ends the current episode at once
(the robot is held safe; the row's reason is ``interrupted``), writes a checkpoint and returns
with status ``interrupted``; ``taskforge run resume=<dir>`` continues. After SIGKILL, a resume
continues from the last checkpoint (see :mod:`taskforge.checkpoint` for the rows after it).
A device error (a lost port, a device fault) ends the current episode with a row whose reason
is ``device error: <the error>``, writes a checkpoint and fails the run with that error; after
the repair, ``resume=`` continues from there with nothing lost (the cut episode's last
transition is not bootstrapped).

Re-seeding: the env is reset with ``seed`` at the start and with a seed drawn from
``(seed, checkpoint index)`` after every checkpoint, on the simulated clock restarting the
simulators too. An uninterrupted run and a run resumed from any checkpoint therefore see the same
episodes, and on the simulated clock both give the same ``episodes.csv``.

Learning-update pauses: when the agent reports an update due, the robot is held in its safe
state, the update runs, and the episode resumes with a fresh cycle and a fresh observation
(:meth:`TimedEnv.resume`); pauses are counted and timed in ``timing.json``, ``run.log`` and
TensorBoard.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from taskforge.agents.base import Agent, AgentSpec
from taskforge.checkpoint import (
    Counters,
    latest_checkpoint,
    truncate_episodes,
    write_checkpoint,
    write_json,
    write_text,
)
from taskforge.compose import Task, compose_task
from taskforge.config import RunParams, run_params
from taskforge.env import TimedEnv, check_transports
from taskforge.errors import DeviceError
from taskforge.params import build_params
from taskforge.registry import REGISTRY

log = logging.getLogger("taskforge.run")
#: checkpoints and learning pauses: to run.log only (not to Hydra's console)
events = logging.getLogger("taskforge.run.events")
events.propagate = False

EPISODE_COLUMNS = (
    "episode", "return", "length", "reason", "outcome", "seed", "wall_time_s", "sim_time_s",
    "total_steps",
    "mean_cycle_ms", "max_lateness_ms", "missed_cycles", "max_packet_age_ms",
)
INTERRUPTED = "interrupted"


@dataclass(frozen=True)
class Prepared:
    """A validated run: everything is checked, nothing is opened."""

    params: RunParams
    task: Task
    agent_cls: type
    agent_params: Any
    config: dict
    #: the config-group choices (task and agent file names), when known
    choices: dict = field(default_factory=dict)
    #: a learner's resolved hyper-parameters and their configuration label (None: scripted)
    resolved: tuple[dict, str] | None = None


def prepare(cfg, choices: dict | None = None) -> Prepared:
    """Validate the whole root config (run keys, task, agent). Raises ConfigError."""
    from omegaconf import OmegaConf

    params = run_params(cfg)
    task = compose_task(cfg.task)
    check_transports(task, params.clock)
    agent_cfg = OmegaConf.to_container(cfg.agent, resolve=True)
    agent_type = agent_cfg.pop("type", None)
    if agent_type is None:
        from taskforge.errors import ConfigError

        raise ConfigError("agent.type", "the name of a registered agent", hint="missing")
    agent_cls = REGISTRY.get("agent", agent_type, "agent.type")
    agent_params = build_params(agent_cls.Params, agent_cfg, "agent", reserved=("type",))
    resolved = agent_cls.validate(agent_params, agent_spec(TimedEnv(task, clock=params.clock)),
                                  "agent")
    config = OmegaConf.to_container(cfg, resolve=True)
    return Prepared(params, task, agent_cls, agent_params, config, dict(choices or {}),
                    resolved)


def agent_spec(env: TimedEnv) -> AgentSpec:
    t = env.task
    return AgentSpec(
        task=t.name,
        observation_space=env.observation_space,
        action_space=env.action_space,
        layout=dict(env.layout),
        action_ranges={a.name: (a.low, a.high) for a in t.actions},
        action_cycle=t.timing.action_cycle,
        episode_steps=t.timing.steps,
        devices=tuple(t.devices),
    )


@dataclass
class _Timing:
    """Per-step timing samples of the run, and of the current episode."""

    dt: float
    cycles: list[float] = field(default_factory=list)
    lateness: list[float] = field(default_factory=list)
    ages: list[float] = field(default_factory=list)
    missed: int = 0
    episode_start: int = 0
    missed_before: int = 0

    def add(self, info: dict) -> None:
        self.cycles.append(info["cycle"])
        self.lateness.append(info["lateness"])
        self.ages.append(max(info["packet_age"].values(), default=0.0))
        self.missed += info["missed"]

    def episode_row(self) -> dict:
        s = self.episode_start
        cyc, late, age = self.cycles[s:], self.lateness[s:], self.ages[s:]
        row = {
            "mean_cycle_ms": round(1e3 * float(np.mean(cyc)), 4) if cyc else "",
            "max_lateness_ms": round(1e3 * max(late), 4) if late else "",
            "missed_cycles": self.missed - self.missed_before,
            "max_packet_age_ms": round(1e3 * max(age), 4) if age else "",
        }
        self.missed_before, self.episode_start = self.missed, len(self.cycles)
        return row

    def summary(self) -> dict:
        err = np.abs(np.asarray(self.cycles[1:]) - self.dt) * 1e3 if len(self.cycles) > 1 else []
        ages = np.asarray(self.ages) * 1e3
        late = np.asarray(self.lateness) * 1e3

        def pct(a, q):
            return round(float(np.percentile(a, q)), 4) if len(a) else None

        return {
            "steps": len(self.cycles),
            "action_cycle_ms": self.dt * 1e3,
            "cycle_error_ms": {"p50": pct(err, 50), "p99": pct(err, 99),
                               "max": pct(err, 100)},
            "mean_cycle_ms": round(float(np.mean(self.cycles)) * 1e3, 6) if self.cycles else None,
            "lateness_ms": {"p50": pct(late, 50), "p99": pct(late, 99), "max": pct(late, 100)},
            "missed_cycles": self.missed,
            "packet_age_ms": {"p50": pct(ages, 50), "p99": pct(ages, 99), "max": pct(ages, 100)},
        }


class _StopFlag:
    """SIGINT / SIGTERM set the flag (the run ends its episode, checkpoints and returns); a
    second signal raises KeyboardInterrupt, except during the teardown (``teardown = True``:
    the files and the robot's safe state are being written; signals are only recorded).
    Installed only in the main thread."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.teardown = False
        self._saved: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._saved[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signal is not None and not self.teardown:
            raise KeyboardInterrupt
        self.signal = self.signal or signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)


class _Run:
    """The state of one run segment (a fresh run, or a resumed one up to its end)."""

    def __init__(self, prep: Prepared, run_dir: Path, counters: Counters, resume: bool):
        self.prep, self.p, self.dir, self.c = prep, prep.params, run_dir, counters
        self.timing = _Timing(prep.task.timing.action_cycle)
        self.returns: list[float] = _returns(run_dir / "episodes.csv")
        self.t0 = time.monotonic()
        self.clock0 = 0.0
        self.tb = _tensorboard(run_dir, counters.steps + 1 if counters.segment else 0,
                               resume) if prep.params.tensorboard else None
        self.status = "running"
        self.error: str | None = None
        self.agent: Agent | None = None

    # -- records ----------------------------------------------------------------------------
    def run_json(self) -> dict:
        a, p = self.agent, self.p
        r = self.returns
        return {
            "task": self.prep.task.name, "task_config": self.prep.choices.get("task"),
            "agent": self.prep.config.get("agent", {}).get("type"),
            "algorithm": getattr(a, "algorithm", None), "learns": bool(getattr(a, "learns", 0)),
            "configuration": a.configuration() if a else None,
            "hyperparameters": a.hyperparameters() if a else {},
            "seed": p.seed, "clock": p.clock, "steps": p.steps, "status": self.status,
            "episodes": self.c.episodes, "total_steps": self.c.steps,
            "mean_return": float(np.mean(r)) if r else None,
            "final_mean_return": float(np.mean(r[-10:])) if r else None,
            "pauses": self.c.pauses, "pause_s": round(self.c.pause_s, 6),
            **({"error": self.error} if self.error else {}),
        }

    def write_run_json(self) -> None:
        write_json(self.dir / "run.json", self.run_json())

    def scalar(self, tag: str, value: float, step: int | None = None) -> None:
        if self.tb is not None:
            self.tb.add_scalar(tag, value, self.c.steps if step is None else step)

    def checkpoint(self) -> None:
        self.c.segment += 1
        self._fold_times()
        write_checkpoint(self.dir, self.c, self.agent.save, keep=self.p.keep_checkpoints)
        self.write_run_json()
        events.info("checkpoint at step %d (episode %d)", self.c.steps, self.c.episodes)

    def _fold_times(self) -> None:
        now = time.monotonic()
        self.c.wall_s += now - self.t0
        self.t0 = now

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def execute(prep: Prepared, run_dir: Path, *, resume: bool = False) -> dict:
    """Run ``prep`` and write the run directory (``resume``: continue the run already in it).

    Returns the run's summary: ``episodes``, ``mean_return`` (over every finished episode, the
    study's performance measure), ``status`` and the timing summary also in ``timing.json``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    counters = _start_files(prep, run_dir, resume)
    run = _Run(prep, run_dir, counters, resume)
    handler = logging.FileHandler(run_dir / "run.log")
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(handler)
    events.addHandler(handler)
    events.setLevel(logging.INFO)
    env = TimedEnv(prep.task, clock=prep.params.clock)
    with _StopFlag() as stop:
        try:
            _run(run, env, stop, resume)
        except BaseException as exc:  # the figures of a failed run matter most: write them too
            run.status, run.error = "failed", f"{type(exc).__name__}: {exc}"
            events.error("run failed: %s", run.error)
            raise
        finally:
            stop.teardown = True
            env.close()
            summary = run.timing.summary()
            summary.update(outcome=run.status, pauses=_pause_summary(run.c),
                           devices=dict(env.last_telemetry))
            (run_dir / "timing.json").write_text(json.dumps(summary, indent=2))
            run.write_run_json()
            run.close()
            log.removeHandler(handler)
            events.removeHandler(handler)
            handler.close()
    mean = float(np.mean(run.returns)) if run.returns else None
    return {"episodes": run.c.episodes, "mean_return": mean, "status": run.status,
            "timing": summary, "run_dir": str(run_dir)}


def _start_files(prep: Prepared, run_dir: Path, resume: bool) -> Counters:
    """Write the files of a new run, or repair those of a resumed one (rows after the last
    checkpoint moved aside); return the counters to continue from."""
    if not resume:
        _write_config(prep.config, run_dir / "config.yaml")
        with (run_dir / "episodes.csv").open("w", newline="") as fh:
            csv.writer(fh).writerow(EPISODE_COLUMNS)
        return Counters()
    _write_config(prep.config, run_dir / "config.yaml")  # a new steps= lasts past a kill
    found = latest_checkpoint(run_dir)
    counters = found[1] if found else Counters()
    moved = truncate_episodes(run_dir / "episodes.csv", counters.episodes, EPISODE_COLUMNS)
    with (run_dir / "run.log").open("a") as fh:
        where = f"step {counters.steps}" if found else "the start"
        fh.write(f"resume from {where} "
                 f"(episode {counters.episodes}); {moved} later episode rows moved to "
                 f"episodes.discarded.csv\n")
    return counters


def _run(run: _Run, env: TimedEnv, stop: _StopFlag, resume: bool) -> None:
    p = run.p
    agent = run.prep.agent_cls(run.prep.agent_params, agent_spec(env), seed=p.seed)
    run.agent = agent
    found = latest_checkpoint(run.dir) if resume else None
    if found:
        agent.load(found[0] / "agent")
    run.write_run_json()
    bar = _progress(p, run.c.steps)
    try:
        _loop(run, env, agent, stop, bar)
    finally:
        bar.close()


def _segment_seed(seed: int, segment: int) -> int:
    if segment == 0:
        return seed
    return int(np.random.SeedSequence([seed, segment]).generate_state(1)[0] & 0x7FFFFFFF)


def _loop(run: _Run, env: TimedEnv, agent: Agent, stop: _StopFlag, bar) -> None:
    """Episodes until ``steps`` (see the module docstring); one row per finished episode, and
    one for the episode a device error ends (see :func:`_on_device_error`)."""
    p, c = run.p, run.c
    if c.steps >= p.steps or stop.signal is not None:  # a resume with nothing left to do
        run.status = "completed" if stop.signal is None else INTERRUPTED
        events.info("nothing to run: %d steps done of %d", c.steps, p.steps)
        return
    limit = p.steps + run.prep.task.timing.steps
    next_ckpt = (c.steps // p.checkpoint_every + 1) * p.checkpoint_every
    with (run.dir / "episodes.csv").open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=EPISODE_COLUMNS)
        ep = _Episode(c.steps)
        try:
            _episodes(run, env, agent, stop, bar, fh, writer, ep, limit, next_ckpt)
        except DeviceError as exc:
            _on_device_error(run, env, fh, writer, ep, exc)
            raise
    run.status = INTERRUPTED if stop.signal is not None else "completed"
    if stop.signal is not None:
        log.warning("interrupted by %s at step %d; resume with: taskforge run resume=%s",
                    signal.Signals(stop.signal).name, c.steps, run.dir)


@dataclass
class _Episode:
    """The episode in progress (what a device error must not lose)."""

    steps: int  #: total steps of the run so far, this episode's included
    ep_return: float = 0.0
    ep_len: int = 0
    saved: int = -1  #: total steps at the last checkpoint (-1: the segment's start)

    def __post_init__(self) -> None:
        if self.saved < 0:
            self.saved = self.steps


def _on_device_error(run: _Run, env: TimedEnv, fh, writer, ep: _Episode,
                     exc: DeviceError) -> None:
    """A device failed mid-run: the episode in progress gets its row (reason ``device error:
    ...``), and a checkpoint keeps everything learnt, so that ``resume=`` after the repair
    continues from here. The original error is re-raised by the caller, whatever happens here."""
    c = run.c
    if not ep.ep_len and ep.steps == ep.saved:
        return  # nothing since the last checkpoint (e.g. the first reset failed): keep it
    try:
        if ep.ep_len:
            c.steps, c.episodes = ep.steps, c.episodes + 1
            _finish_episode(run, env, writer, fh, ep.ep_return, ep.ep_len,
                            f"device error: {exc}", {})
        _sync(fh)
        _fold_clock(run, env)
        run.checkpoint()
        log.warning("device error at step %d; after fixing it, resume with: taskforge run "
                    "resume=%s", c.steps, run.dir)
    except Exception as inner:  # the device error is what the user must see
        log.error("could not save the run after the device error: %s: %s",
                  type(inner).__name__, inner)


def _episodes(run: _Run, env: TimedEnv, agent: Agent, stop: _StopFlag, bar, fh, writer,
              ep: _Episode, limit: int, next_ckpt: int) -> None:
    """The run's episodes until ``steps``; ``ep`` tracks the one in progress."""
    p, c = run.p, run.c
    obs, info = _segment_reset(run, env, agent)
    while True:
        action = agent.act(obs, info)
        for device, command in agent.commands().items():
            env.command(device, command)
        obs, reward, term, trunc, info = env.step(action)
        ep.steps, ep.ep_return, ep.ep_len = ep.steps + 1, ep.ep_return + reward, ep.ep_len + 1
        steps = ep.steps
        reason = info.get("reason") or ""
        if not (term or trunc) and (stop.signal is not None or steps >= limit):
            env.hold()  # the run cuts the episode here: the robot stops now
            trunc, reason = True, INTERRUPTED if stop.signal is not None else "end of run"
        agent.observe(obs, action, reward, term, trunc, info)  # a cut bootstraps
        run.timing.add(info)
        done = term or trunc
        if agent.update_due():
            _pause(run, env, agent, steps)
            if not done and stop.signal is not None:  # stopped during the update
                done, reason = True, INTERRUPTED  # the robot is still held
            elif not done:
                obs, info = env.resume()
        if not done:
            continue
        c.steps, c.episodes = steps, c.episodes + 1
        ep_len, ep.ep_len = ep.ep_len, 0
        _finish_episode(run, env, writer, fh, ep.ep_return, ep_len, reason, info)
        bar.update(ep_len)
        bar.set_postfix(episodes=c.episodes, ret=f"{np.mean(run.returns[-10:]):.3f}",
                        missed=run.timing.missed, pauses=c.pauses)
        ep.ep_return = 0.0
        final = stop.signal is not None or steps >= p.steps
        if final or steps >= next_ckpt:
            _sync(fh)
            _fold_clock(run, env)
            run.checkpoint()
            ep.saved = steps
            next_ckpt = (steps // p.checkpoint_every + 1) * p.checkpoint_every
            if final:
                break
            obs, info = _segment_reset(run, env, agent)
        else:
            obs, info = _reset(run, env, agent, None)


def _segment_reset(run: _Run, env: TimedEnv, agent: Agent):
    """The reset that starts a segment: seeded from (seed, checkpoint index); on the simulated
    clock the simulators restart at time 0, so the segment's clock time counts from there."""
    before = env.runtime.now() if env._runtime is not None else None
    obs, info = _reset(run, env, agent, _segment_seed(run.p.seed, run.c.segment))
    if env.clock == "sim":
        run.clock0 = 0.0
    else:
        run.clock0 = env.runtime.now() if before is None else before
    return obs, info


def _sync(fh) -> None:
    """Episode rows on disk before the checkpoint that counts them (a power cut keeps both)."""
    fh.flush()
    os.fsync(fh.fileno())


def _reset(run: _Run, env: TimedEnv, agent: Agent, seed: int | None):
    obs, info = env.reset(seed=seed)
    for line in info.get("reset_log", ()):
        log.warning("reset: %s", line)
    agent.reset(obs, info)
    return obs, info


def _fold_clock(run: _Run, env: TimedEnv) -> None:
    """Add this segment's runtime-clock time to the counters (a re-seed restarts the
    simulated clock at 0)."""
    run.c.clock_s += env.runtime.now() - run.clock0
    run.clock0 = env.runtime.now()


def _pause(run: _Run, env: TimedEnv, agent: Agent, steps: int) -> None:
    """A learning-update pause: hold the robot safe, update, log the pause and the losses."""
    env.hold()
    t = time.monotonic()
    agent.update()
    dt = time.monotonic() - t
    c = run.c
    c.pauses, c.pause_s, c.pause_max_s = c.pauses + 1, c.pause_s + dt, max(c.pause_max_s, dt)
    events.info("learning update %d: robot held %.3f s (step %d)", c.pauses, dt, steps)
    run.scalar("pauses/duration_s", dt, steps)
    for key, value in agent.pop_metrics().items():
        run.scalar(key, value, steps)


def _finish_episode(run: _Run, env: TimedEnv, writer, fh, ep_return: float, ep_len: int,
                    reason: str, info: dict) -> None:
    c, p = run.c, run.p
    run.returns.append(round(ep_return, 6))  # as episodes.csv has it: a resume reads those
    if reason and reason != "time limit":
        log.warning("episode %d ended: %s", c.episodes, reason)
    wall = "" if p.clock == "sim" else round(c.wall_s + time.monotonic() - run.t0, 4)
    timing = run.timing.episode_row()
    writer.writerow({
        "episode": c.episodes, "return": round(ep_return, 6), "length": ep_len,
        "reason": reason, "outcome": " ".join(info.get("outcome", ())), "seed": p.seed,
        "wall_time_s": wall, "sim_time_s": round(c.clock_s + env.runtime.now() - run.clock0, 4),
        "total_steps": c.steps, **timing,
    })
    fh.flush()
    run.scalar("episode/return", ep_return)
    run.scalar("episode/length", ep_len)
    run.scalar("timing/missed_cycles", timing["missed_cycles"])
    if timing["max_lateness_ms"] != "":
        run.scalar("timing/max_lateness_ms", timing["max_lateness_ms"])
    if agent_learns(run.agent):
        for key, value in run.agent.pop_metrics().items():
            run.scalar(key, value)


def agent_learns(agent: Agent | None) -> bool:
    return bool(agent is not None and agent.learns)


def _pause_summary(c: Counters) -> dict:
    return {"count": c.pauses, "total_s": round(c.pause_s, 6), "max_s": round(c.pause_max_s, 6),
            "mean_s": round(c.pause_s / c.pauses, 6) if c.pauses else None}


def _returns(csv_path: Path) -> list[float]:
    if not csv_path.exists():
        return []
    with csv_path.open(newline="") as fh:
        return [float(r["return"]) for r in csv.DictReader(fh)]


def _tensorboard(run_dir: Path, purge_step: int, resume: bool):
    """A TensorBoard writer; on a resume, the events the dead process wrote after its
    checkpoint (steps from ``purge_step``) are dropped."""
    from torch.utils.tensorboard import SummaryWriter

    if resume:
        _after_older_event_files(run_dir / "tb")
    return SummaryWriter(str(run_dir / "tb"), purge_step=purge_step if resume else None)


def _after_older_event_files(tb_dir: Path) -> None:
    """Wait (at most a second) until a new event file sorts after the existing ones.

    TensorBoard reads a directory's event files in name order, and the purge of a resume only
    works if its file comes last. The names start with the creation second, then the host, the
    pid and a per-process counter, so two files of one process in one second sort by that
    counter as text ("...pid.10" before "...pid.9"): a new second makes the order certain."""
    newest = 0
    for f in tb_dir.glob("events.out.tfevents.*"):
        stamp = f.name.split(".")[3]
        newest = max(newest, int(stamp)) if stamp.isdigit() else newest
    wait = newest + 1 - time.time()
    if 0 < wait <= 1.0:
        time.sleep(wait)


def _progress(p: RunParams, initial: int):
    from tqdm import tqdm

    return tqdm(total=p.steps, initial=initial, unit="step", disable=not p.progress,
                dynamic_ncols=True, mininterval=0.5)


def _write_config(config: dict, path: Path) -> None:
    from omegaconf import OmegaConf

    clean = {k: v for k, v in config.items() if k != "hydra"}
    write_text(path, OmegaConf.to_yaml(OmegaConf.create(clean)))


def resume_config(run_dir: Path, overrides: list[str]):
    """The config of the run in ``run_dir`` with ``overrides`` of the run-level keys that may
    change on a resume (``steps``, ``progress``, ``checkpoint_every``...)."""
    from omegaconf import OmegaConf

    from taskforge.errors import ConfigError

    path = run_dir / "config.yaml"
    if not path.exists():
        raise ConfigError("resume", "a run directory (with config.yaml)", str(run_dir))
    cfg = OmegaConf.load(path)
    allowed = {"steps", "progress", "checkpoint_every", "keep_checkpoints", "tensorboard"}
    for item in overrides:
        key = item.partition("=")[0]
        if key == "resume":
            continue
        if key not in allowed:
            raise ConfigError(key, "only " + ", ".join(sorted(allowed)) + " may change on a "
                              "resume", item)
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([item]))
    cfg.resume = None
    choices = {}
    if (run_dir / "run.json").exists():
        choices = {"task": json.loads((run_dir / "run.json").read_text()).get("task_config")}
    return cfg, choices


def summary_line(summary: dict) -> str:
    """The one line ``taskforge run`` prints at the end of a run."""
    t, mean = summary["timing"], summary["mean_return"]
    return (f"{summary['episodes']} episodes, mean return "
            f"{'n/a' if mean is None else f'{mean:.4f}'}; missed cycles {t['missed_cycles']}, "
            f"cycle error p99 {t['cycle_error_ms']['p99']} ms, packet age p99 "
            f"{t['packet_age_ms']['p99']} ms; {t['pauses']['count']} learning pauses")


__all__ = ["EPISODE_COLUMNS", "Counters", "Prepared", "agent_spec", "asdict", "execute",
           "prepare", "resume_config", "summary_line"]
