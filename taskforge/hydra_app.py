"""The Hydra application behind ``taskforge run`` (single runs and ``-m`` multirun sweeps).

Each job validates its config first (a ConfigError exits the job with status 2 and one line),
then runs in Hydra's output directory for the job, which becomes the run directory. In a
multirun, a job that fails prints its one line, leaves it in ``error.txt`` in its directory, and
the sweep goes on (the report lists it); Ctrl-C stops the sweep.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import hydra
from omegaconf import DictConfig

from taskforge.errors import ConfigError, TaskforgeError


@hydra.main(config_path="pkg://taskforge.conf", config_name="config", version_base=None)
def _job(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from taskforge.run import execute, prepare

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    try:
        prep = prepare(cfg, choices=dict(hc.runtime.choices))
        summary = execute(prep, run_dir)
    except TaskforgeError as exc:
        code = 2 if isinstance(exc, ConfigError) else 1
        if hc.mode != RunMode.MULTIRUN:
            print(f"taskforge: error: {exc}", file=sys.stderr)
            sys.exit(code)
        print(f"taskforge: error: job {hc.job.num} ({run_dir}): {exc}", file=sys.stderr)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(f"{exc}\n")
        return None
    return report_end(summary)


def report_end(summary: dict) -> float | None:
    """Print the run's last lines; exit 130 for an interrupted run (checkpointed)."""
    from taskforge.run import summary_line

    print(summary_line(summary))
    print(f"run directory: {summary['run_dir']}")
    if summary["status"] == "interrupted":
        print(f"taskforge: interrupted; checkpoint written. Resume with: taskforge run "
              f"resume={summary['run_dir']}", file=sys.stderr)
        sys.exit(130)
    return summary["mean_return"]


def launch(args: Sequence[str]) -> int:
    """Run the Hydra app with ``args`` as its command line."""
    saved = sys.argv
    sys.argv = ["taskforge-run", *args]
    try:
        _job()
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    finally:
        sys.argv = saved
    return 0
