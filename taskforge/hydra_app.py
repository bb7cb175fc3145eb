"""The Hydra application behind ``taskforge run`` (single runs and ``-m`` multirun sweeps).

Each job validates its config first (a ConfigError exits the job with status 2 and one line),
then runs in Hydra's output directory for the job, which becomes the run directory.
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

    from taskforge.run import execute, prepare

    try:
        prep = prepare(cfg)
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        summary = execute(prep, run_dir)
    except ConfigError as exc:
        print(f"taskforge: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except TaskforgeError as exc:
        print(f"taskforge: error: {exc}", file=sys.stderr)
        sys.exit(1)
    t = summary["timing"]
    mean = summary["mean_return"]
    print(f"{summary['episodes']} episodes, mean return "
          f"{'n/a' if mean is None else f'{mean:.4f}'}; missed cycles {t['missed_cycles']}, "
          f"cycle error p99 {t['cycle_error_ms']['p99']} ms, packet age p99 "
          f"{t['packet_age_ms']['p99']} ms")
    print(f"run directory: {run_dir}")
    return mean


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
