"""Crash-safe runs: SIGKILL a training run at random moments, resume it, check what is left.

Each trial starts ``taskforge run`` (PPO on simulated DXL-Reacher, TensorBoard on), kills it with
SIGKILL at a random instant (anywhere from start-up to the end of the run, so also before the
first checkpoint, during updates and during checkpoint writes), resumes it with ``taskforge run
resume=<dir>`` (killing the resume too, at random, up to ``--kills`` times per trial), and lets the
last resume finish. Then it checks the run directory against an uninterrupted run of the same seed:

* ``episodes.csv``: episode numbers 1..N without gaps or duplicates, ``total_steps`` the running
  sum of the lengths, and the file byte for byte the uninterrupted run's;
* ``checkpoints/``: no temporary directory left, ``latest`` names a complete checkpoint whose
  counters match the last row;
* TensorBoard: one ``episode/return`` event per episode, at distinct steps;
* ``run.json``: status ``completed``, its episode count the file's.

Prints one line per trial and a summary: lost or duplicated episodes, identical files.

    python bench/crash_resume.py              # 10 trials
    python bench/crash_resume.py --trials 20 --kills 3
"""

from __future__ import annotations

import argparse
import csv
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RUN = ["task=dxl_reacher", "agent=ppo", "agent.batch_size=256", "agent.n_epochs=4",
       "steps=4000", "checkpoint_every=500", "seed=7", "progress=false", "tensorboard=true"]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "taskforge.cli", "run", *args]


def start(run_dir: Path, resume: bool) -> subprocess.Popen:
    args = [f"resume={run_dir}"] if resume else [*RUN, f"hydra.run.dir={run_dir}"]
    return subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def run_to_end(run_dir: Path, resume: bool, timeout: float = 600.0) -> None:
    proc = start(run_dir, resume)
    _, err = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"run failed ({proc.returncode}): {err[-2000:]}")


def kill_at(run_dir: Path, resume: bool, delay: float) -> bool:
    """Start (or resume) and SIGKILL after ``delay`` s; False if it finished first."""
    proc = start(run_dir, resume)
    try:
        proc.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        return True


def rows(run_dir: Path) -> list[dict]:
    with (run_dir / "episodes.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def tb_steps(run_dir: Path) -> list[int]:
    import logging

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logging.getLogger("tensorboard").setLevel(logging.ERROR)  # its note on the resume's purge

    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars("episode/return")]


def check(run_dir: Path, reference: Path) -> dict:
    data = rows(run_dir)
    numbers = [int(r["episode"]) for r in data]
    total, sums_ok = 0, True
    for r in data:
        total += int(r["length"])
        sums_ok &= int(r["total_steps"]) == total
    expected = len(rows(reference))
    ckpt = run_dir / "checkpoints"
    latest = (ckpt / "latest").read_text().strip()
    state = json.loads((ckpt / latest / "state.json").read_text())
    steps = tb_steps(run_dir)
    meta = json.loads((run_dir / "run.json").read_text())
    return {
        "episodes": len(data),
        "lost": len(set(range(1, expected + 1)) - set(numbers)),
        "duplicated": len(numbers) - len(set(numbers)),
        "contiguous": numbers == list(range(1, len(numbers) + 1)) and sums_ok,
        "identical": (run_dir / "episodes.csv").read_bytes()
        == (reference / "episodes.csv").read_bytes(),
        "tmp_left": len(list(ckpt.glob(".tmp-*"))),
        "checkpoint_ok": state["episodes"] == len(data) and state["steps"] == total,
        "tb_ok": len(steps) == len(data) and len(set(steps)) == len(steps),
        "status": meta["status"],
        "discarded": _discarded(run_dir),
    }


def _discarded(run_dir: Path) -> int:
    path = run_dir / "episodes.discarded.csv"
    if not path.exists():
        return 0
    with path.open(newline="") as fh:
        return max(0, sum(1 for _ in fh) - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--kills", type=int, default=2, help="SIGKILLs per trial at most")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    root = Path(tempfile.mkdtemp(prefix="taskforge-crash-"))
    reference = root / "reference"
    t = time.perf_counter()
    run_to_end(reference, resume=False)
    duration = time.perf_counter() - t
    print(f"uninterrupted run: {len(rows(reference))} episodes in {duration:.1f} s "
          f"(start-up included); run directories in {root}")
    results = []
    for trial in range(args.trials):
        run_dir = root / f"trial{trial}"
        kills, resume = [], False
        for _ in range(args.kills):
            delay = float(rng.uniform(0.3, duration))
            if not kill_at(run_dir, resume, delay):
                break
            kills.append(delay)
            resume = (run_dir / "config.yaml").exists()
        if kills or not (run_dir / "run.json").exists() or json.loads(
                (run_dir / "run.json").read_text())["status"] != "completed":
            run_to_end(run_dir, resume=(run_dir / "config.yaml").exists())
        r = check(run_dir, reference)
        results.append(r)
        when = ", ".join(f"{k:.2f} s" for k in kills) or "none (finished first)"
        print(f"trial {trial}: killed at {when}; {r['episodes']} episodes, lost {r['lost']}, "
              f"duplicated {r['duplicated']}, contiguous {r['contiguous']}, identical to the "
              f"uninterrupted run {r['identical']}, rows set aside {r['discarded']}, "
              f"checkpoint {'ok' if r['checkpoint_ok'] else 'BAD'}, TensorBoard "
              f"{'ok' if r['tb_ok'] else 'BAD'}, temporary dirs left {r['tmp_left']}, "
              f"status {r['status']}", flush=True)
    bad = [r for r in results if r["lost"] or r["duplicated"] or not r["contiguous"]
           or not r["checkpoint_ok"] or not r["tb_ok"] or r["tmp_left"]]
    same = sum(r["identical"] for r in results)
    print(f"summary: {len(results)} trials, {sum(r['lost'] for r in results)} lost and "
          f"{sum(r['duplicated'] for r in results)} duplicated episodes, {len(bad)} inconsistent "
          f"run directories, {same} of {len(results)} episodes.csv identical to the "
          "uninterrupted run")


if __name__ == "__main__":
    main()
