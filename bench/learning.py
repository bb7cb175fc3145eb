"""Learning benchmark: the study's algorithms on a simulated task for the study's 50,000 steps.

Prints, per agent: wall time, environment steps per second including learning (updates, pauses,
checkpoints), the average return over the whole learning period (the study's performance), the
final 10 episodes' mean, and the learning-update pauses; then the scripted agent's and the random
agent's mean returns on the same task and seed, for scale.

    python bench/learning.py                                  # PPO and TRPO on DXL-Reacher
    python bench/learning.py --agents ppo trpo ddpg soft_q --task ur_reacher_2 --steps 150000
    python bench/learning.py --config ppo=16 --config trpo=8  # the study's configurations

Each agent runs through ``taskforge.run.execute`` exactly as ``taskforge run`` does (run
directories under ``--out``, a temporary directory by default).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

SCRIPTED = {"dxl_reacher": "pid", "dxl_tracker": "pid", "ur_reacher_2": "movej_script",
            "ur_reacher_6": "movej_script", "create_mover": "wall_avoider",
            "create_docker": "seek_dock"}
DEFAULT_CONFIGS = {"ppo": "16", "trpo": "8"}


def run_one(task: str, agent: str, steps: int, seed: int, out: Path, extra: list[str]) -> dict:
    from taskforge.config import load_config
    from taskforge.run import execute, prepare

    prep = prepare(load_config([f"task={task}", f"agent={agent}", f"steps={steps}",
                                f"seed={seed}", "progress=false", "tensorboard=false",
                                *extra]), choices={"task": task})
    t = time.perf_counter()
    summary = execute(prep, out / f"{task}_{agent}_s{seed}")
    wall = time.perf_counter() - t
    meta = json.loads((Path(summary["run_dir"]) / "run.json").read_text())
    return {"agent": agent, "configuration": meta["configuration"], "wall_s": wall,
            "steps": meta["total_steps"], "steps_per_s": meta["total_steps"] / wall,
            "mean": meta["mean_return"], "final10": meta["final_mean_return"],
            "episodes": meta["episodes"], "pauses": meta["pauses"],
            "pause_s": meta["pause_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="dxl_reacher")
    ap.add_argument("--agents", nargs="+", default=["ppo", "trpo"])
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", action="append", default=[],
                    help="agent=K: the study's configuration K (paper_config) for that agent; "
                         "agent=default for the library defaults")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    configs = dict(DEFAULT_CONFIGS)
    configs.update(dict(c.split("=", 1) for c in args.config))
    out = args.out or Path(tempfile.mkdtemp(prefix="taskforge-bench-"))
    print(f"task {args.task}, {args.steps} steps, seed {args.seed}, simulated clock; "
          f"run directories in {out}")
    rows = []
    for agent in args.agents:
        k = configs.get(agent, "default")
        extra = [] if k == "default" else [f"agent.paper_config={k}"]
        rows.append(run_one(args.task, agent, args.steps, args.seed, out, extra))
        _print(rows[-1])
    for agent in (SCRIPTED.get(args.task), "random"):
        if agent:
            _print(run_one(args.task, agent, args.steps, args.seed, out, []))


def _print(r: dict) -> None:
    print(f"{r['agent']:>12} {r['configuration'] or 'scripted':<10} wall {r['wall_s']:7.1f} s  "
          f"{r['steps_per_s']:8.0f} steps/s  mean return {r['mean']:9.3f}  final-10 mean "
          f"{r['final10']:9.3f}  ({r['episodes']} episodes, {r['pauses']} pauses "
          f"{r['pause_s']:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
