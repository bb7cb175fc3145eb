"""``taskforge report``: the study's tables and figures from finished run directories.

A **run directory** is any directory holding ``run.json`` and ``episodes.csv``; they are found
recursively under each given path (a Hydra multirun sweep directory holds one per job). The
**performance** of a run is the mean of all its episodic returns over the whole learning period
(the ``return`` column of ``episodes.csv``), the study's measure; a configuration's performance
is the mean over its runs (seeds), with the standard error of that mean.

Written to the output directory (a figure or table without data is skipped):

``runs.csv``                  one row per run directory, figures or not
``configurations.csv``        one row per (task, algorithm, configuration), best first
``references.csv``            the reference (scripted) agents' level per task
``box_<task>.png``            per-configuration performance, one box per algorithm
``sorted_<task>.png``         per-configuration performance sorted, a panel per algorithm
``consistency.csv``           Pearson and Spearman correlations of the configurations' performance
                              between two tasks, per algorithm
``consistency_<algorithm>_<taskA>_vs_<taskB>.png``  each configuration a line from A to B
``curves_<task>.png``/``.csv``  learning curves on a common grid of environment steps

Runs whose status is ``failed`` or ``running``, and runs without a finished episode, are listed
in ``runs.csv`` but left out of everything else, with a warning. **Reference agents** (drawn as
horizontal levels, not boxes) are every agent that does not learn, or only the agents named with
``--reference-agent``.

Matplotlib and scipy are imported only when a report is written; figures are drawn on the Agg
canvas (no screen needed, no pyplot state).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import re
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hydra.experimental.callback import Callback

from taskforge.errors import ConfigError

log = logging.getLogger("taskforge.report")

Warn = Callable[[str], None]

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.csv"
#: statuses whose runs are listed in runs.csv but left out of the figures and the other tables
EXCLUDED_STATUSES = frozenset({"failed", "running"})
#: at most this many learning curves per task; above it, each algorithm's best configuration
MAX_CURVES = 6
#: at most this many bins on a learning curve's step grid
MAX_BINS = 50
#: at least this many shared configuration labels for a cross-task consistency comparison
MIN_SHARED = 3
FINAL_EPISODES = 10
USAGE = "taskforge report <dir>... [--out DIR] [--reference-agent NAME ...]"


# -- runs -----------------------------------------------------------------------------------
@dataclass
class Run:
    """One run directory: its ``run.json`` keys and its episodes' returns and end steps."""

    path: Path
    task: str
    agent: str
    algorithm: str | None
    learns: bool
    configuration: str | None
    hyperparameters: dict[str, Any]
    seed: Any
    status: str
    meta: dict[str, Any]
    returns: np.ndarray
    steps: np.ndarray  # environment steps at the end of each episode (NaN when unknown)
    excluded: str = ""  # why the run is left out of the figures ("" when it is not)

    @property
    def performance(self) -> float:
        """The mean of every episodic return (NaN without an episode)."""
        return float(np.mean(self.returns)) if len(self.returns) else math.nan

    @property
    def final_mean(self) -> float:
        """The mean return of the last :data:`FINAL_EPISODES` episodes."""
        tail = self.returns[-FINAL_EPISODES:]
        return float(np.mean(tail)) if len(tail) else math.nan

    @property
    def episodes(self) -> int:
        """Finished episodes (rows of ``episodes.csv``)."""
        return len(self.returns)

    @property
    def total_steps(self) -> int | None:
        """Environment steps run: ``run.json``'s (which counts an unfinished last episode),
        else the last episode's end."""
        if isinstance(self.meta.get("total_steps"), int):
            return self.meta["total_steps"]
        if len(self.steps) and not np.isnan(self.steps[-1]):
            return int(self.steps[-1])
        return None

    @property
    def label(self) -> str:
        """The learning algorithm's name (the agent's when ``algorithm`` is missing)."""
        return self.algorithm or self.agent

    @property
    def config_label(self) -> str:
        return self.configuration or "default"


def find_run_dirs(paths: Sequence[Path | str]) -> list[Path]:
    """Every run directory under ``paths`` (recursively, sorted, each once).

    Raises ConfigError for a path that does not exist or is not a directory, and when no run
    directory is found at all."""
    found: dict[Path, Path] = {}
    for given in map(Path, paths):
        if not given.exists():
            raise ConfigError(str(given), "an existing directory", "no such file or directory")
        if not given.is_dir():
            raise ConfigError(str(given), "a directory of runs", "a file")
        for d in _walk(given):
            found.setdefault(d.resolve(), d)
    if not found:
        where = ", ".join(str(p) for p in paths) or "no path"
        raise ConfigError(where, f"run directories (with {RUN_FILE} and {EPISODES_FILE})",
                          "none")
    return sorted(found.values())


def _walk(root: Path) -> Iterable[Path]:
    for dirpath, dirnames, filenames in os.walk(root):
        if RUN_FILE in filenames and EPISODES_FILE in filenames:
            dirnames.clear()  # a run directory holds no other run
            yield Path(dirpath)
        dirnames.sort()


def load_run(run_dir: Path) -> Run:
    """Read one run directory. Raises ConfigError naming the file that is malformed."""
    meta = _read_meta(run_dir / RUN_FILE)
    returns, steps = _read_episodes(run_dir / EPISODES_FILE)
    algorithm = meta.get("algorithm")
    learns = meta.get("learns")
    return Run(
        path=run_dir, task=meta["task"], agent=meta["agent"],
        algorithm=None if algorithm is None else str(algorithm),
        learns=bool(algorithm is not None if learns is None else learns),
        configuration=None if meta.get("configuration") is None else str(meta["configuration"]),
        hyperparameters=dict(meta.get("hyperparameters") or {}), seed=meta.get("seed"),
        status=str(meta.get("status") or ""), meta=meta, returns=returns, steps=steps,
    )


def _read_meta(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), "valid JSON", f"{exc.msg} at line {exc.lineno}") from exc
    except (UnicodeDecodeError, OSError) as exc:
        raise ConfigError(str(path), "a readable UTF-8 JSON file", str(exc)) from exc
    if not isinstance(data, dict):
        raise ConfigError(str(path), "a JSON object", type(data).__name__)
    for key in ("task", "agent"):
        if not isinstance(data.get(key), str) or not data[key]:
            raise ConfigError(str(path), f"a {key!r} name (a string)", data.get(key))
    hp = data.get("hyperparameters")
    if hp is not None and not isinstance(hp, dict):
        raise ConfigError(str(path), "'hyperparameters' as an object", hp)
    return data


def _read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The returns and end steps of ``episodes.csv``. A malformed last row (a run stopped while
    writing it) is dropped; a malformed row anywhere else raises ConfigError."""
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            header = reader.fieldnames or []
    except (UnicodeDecodeError, OSError, csv.Error) as exc:
        raise ConfigError(str(path), "a readable CSV file", str(exc)) from exc
    if "return" not in header:
        raise ConfigError(str(path), "a header with a 'return' column", ",".join(header))
    returns, ends, lengths = [], [], []
    for i, row in enumerate(rows):
        value = _number(row.get("return"))
        if value is None:
            if i == len(rows) - 1:
                break
            raise ConfigError(str(path), f"a number in column 'return' (episode row {i + 1})",
                              row.get("return"))
        returns.append(value)
        ends.append(_number(row.get("total_steps")))
        lengths.append(_number(row.get("length")))
    return np.asarray(returns, dtype=float), _end_steps(ends, lengths)


def _number(text: Any) -> float | None:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _end_steps(ends: list[float | None], lengths: list[float | None]) -> np.ndarray:
    """``total_steps`` per episode; where it is missing, the running sum of ``length``."""
    if all(e is not None for e in ends):
        return np.asarray(ends, dtype=float)
    if all(n is not None for n in lengths):
        return np.cumsum(np.asarray(lengths, dtype=float))
    return np.full(len(ends), math.nan)


def load_runs(paths: Sequence[Path | str], warn: Warn = log.warning) -> list[Run]:
    """Every run under ``paths``, with ``excluded`` set (and warned) for those left out."""
    runs = [load_run(d) for d in find_run_dirs(paths)]
    for run in runs:
        if run.status in EXCLUDED_STATUSES:
            run.excluded = f"status {run.status}"
        elif not len(run.returns):
            run.excluded = "no finished episode"
        if run.excluded:
            warn(f"{run.path}: left out of the figures ({run.excluded})")
    return runs


# -- aggregates -----------------------------------------------------------------------------
@dataclass
class Configuration:
    """The runs (seeds) of one configuration of one algorithm on one task."""

    task: str
    algorithm: str
    configuration: str
    runs: list[Run] = field(default_factory=list)

    @property
    def performances(self) -> np.ndarray:
        return np.asarray([r.performance for r in self.runs])

    @property
    def mean(self) -> float:
        return float(np.mean(self.performances))

    @property
    def stderr(self) -> float:
        """Standard error of the mean over runs (sample std / sqrt(n)); NaN for one run."""
        return _stderr(self.performances)

    @property
    def seeds(self) -> list[Any]:
        return [r.seed for r in self.runs]

    @property
    def hyperparameters(self) -> dict[str, Any]:
        return self.runs[0].hyperparameters


def _stderr(values: np.ndarray) -> float:
    n = len(values)
    return float(np.std(values, ddof=1) / math.sqrt(n)) if n > 1 else math.nan


def split_runs(runs: Sequence[Run], reference_agents: Sequence[str] | None = None
               ) -> tuple[list[Run], list[Run]]:
    """(learning runs, reference runs) among the runs that are not excluded. Reference runs are
    the named agents' runs, or every non-learning agent's when no name is given; runs of other
    non-learning agents are in neither list."""
    names = set(reference_agents or ())
    learning, reference = [], []
    for run in runs:
        if run.excluded:
            continue
        if (run.agent in names) if names else not run.learns:
            reference.append(run)
        elif run.learns:
            learning.append(run)
    return learning, reference


def configurations(runs: Iterable[Run], warn: Warn = log.warning) -> list[Configuration]:
    """Group learning runs by (task, algorithm, configuration label); sorted by task,
    algorithm, then performance descending (ties by label)."""
    groups: dict[tuple[str, str, str], Configuration] = {}
    for run in runs:
        key = (run.task, run.label, run.config_label)
        groups.setdefault(key, Configuration(*key)).runs.append(run)
    for c in groups.values():
        if any(r.hyperparameters != c.hyperparameters for r in c.runs):
            warn(f"{c.task} {c.algorithm} {c.configuration}: runs differ in hyper-parameters; "
                 f"the table shows those of {c.runs[0].path}")
    return sorted(groups.values(), key=lambda c: (c.task, c.algorithm, -c.mean, c.configuration))


def reference_levels(runs: Iterable[Run]) -> dict[str, dict[str, Configuration]]:
    """task -> agent -> its runs (the level is their mean performance)."""
    out: dict[str, dict[str, Configuration]] = defaultdict(dict)
    for run in runs:
        out[run.task].setdefault(run.agent, Configuration(run.task, run.agent, "")).runs.append(
            run)
    return {t: dict(sorted(agents.items())) for t, agents in sorted(out.items())}


def by_task(configs: Iterable[Configuration]) -> dict[str, dict[str, list[Configuration]]]:
    """task -> algorithm -> configurations (in the order given)."""
    out: dict[str, dict[str, list[Configuration]]] = defaultdict(lambda: defaultdict(list))
    for c in configs:
        out[c.task][c.algorithm].append(c)
    return {t: dict(a) for t, a in out.items()}


@dataclass(frozen=True)
class Consistency:
    """The correlation of one algorithm's configurations' performance on two tasks."""

    algorithm: str
    task_a: str
    task_b: str
    labels: tuple[str, ...]
    a: tuple[float, ...]
    b: tuple[float, ...]
    pearson_r: float
    pearson_p: float
    spearman_rho: float
    spearman_p: float


def consistency(configs: Iterable[Configuration]) -> list[Consistency]:
    """Every (algorithm, task A < task B) sharing at least :data:`MIN_SHARED` configuration
    labels, joined on equal labels; the correlations are scipy.stats' (NaN for constant
    performance)."""
    perf: dict[str, dict[str, dict[str, float]]] = defaultdict(lambda: defaultdict(dict))
    for c in configs:
        perf[c.algorithm][c.task][c.configuration] = c.mean
    out = []
    for algorithm, tasks in sorted(perf.items()):
        names = sorted(tasks)
        for i, ta in enumerate(names):
            for tb in names[i + 1:]:
                shared = sorted(set(tasks[ta]) & set(tasks[tb]))
                if len(shared) >= MIN_SHARED:
                    a = tuple(tasks[ta][k] for k in shared)
                    b = tuple(tasks[tb][k] for k in shared)
                    out.append(Consistency(algorithm, ta, tb, tuple(shared), a, b,
                                           *_correlations(a, b)))
    return out


def _correlations(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # constant input: NaN, said in the table
        p = stats.pearsonr(a, b)
        s = stats.spearmanr(a, b)
    return float(p.statistic), float(p.pvalue), float(s.statistic), float(s.pvalue)


# -- learning curves ------------------------------------------------------------------------
def step_edges(runs: Sequence[Run], max_bins: int = MAX_BINS) -> np.ndarray:
    """A common grid of environment steps for ``runs``: ``0, w, 2w, ...`` up to their last
    episode's end, with ``w`` the larger of (last end / ``max_bins``, rounded up) and the
    longest episode, so that every run has an episode ending in every bin it covers."""
    ends = [r.steps[np.isfinite(r.steps)] for r in runs]
    ends = [e for e in ends if len(e)]
    if not ends:
        return np.zeros(0)
    last = max(float(e[-1]) for e in ends)
    longest = max(float(np.max(np.diff(e, prepend=0.0))) for e in ends)
    width = max(math.ceil(last / max_bins), math.ceil(longest), 1)
    return np.arange(math.ceil(last / width) + 1, dtype=float) * width


def bin_returns(steps: np.ndarray, returns: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The mean return of the episodes ending in each bin ``(edges[i], edges[i + 1]]``
    (NaN for a bin where no episode ends; episodes outside the grid are ignored)."""
    n = len(edges) - 1
    if n < 1:
        return np.zeros(0)
    ok = np.isfinite(steps)
    idx = np.searchsorted(edges, steps[ok], side="left") - 1
    idx = np.where(steps[ok] <= edges[0], 0, idx)
    keep = (idx >= 0) & (idx < n)
    sums = np.bincount(idx[keep], weights=returns[ok][keep], minlength=n)
    counts = np.bincount(idx[keep], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


@dataclass(frozen=True)
class Curve:
    """One configuration's learning curve: per bin, the mean over runs and its standard
    error (NaN with fewer than 2 runs in the bin) and the number of runs with data."""

    config: Configuration
    mean: np.ndarray
    stderr: np.ndarray
    count: np.ndarray


def curve(config: Configuration, edges: np.ndarray) -> Curve:
    """Bin each run's returns on ``edges`` and average over the runs."""
    per_run = np.asarray([bin_returns(r.steps, r.returns, edges) for r in config.runs])
    have = np.isfinite(per_run)
    count = have.sum(axis=0)
    total = np.where(have, per_run, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        dev = np.where(have, per_run - mean, 0.0)
        var = (dev**2).sum(axis=0) / np.maximum(count - 1, 1)
        err = np.where(count > 1, np.sqrt(var / np.maximum(count, 1)), np.nan)
    return Curve(config, mean, err, count)


def shown_curves(per_algorithm: dict[str, list[Configuration]]) -> tuple[set[int], bool]:
    """Which configurations of a task get a curve (by ``id``), and whether only each
    algorithm's best is shown (when there are more than :data:`MAX_CURVES`)."""
    every = [c for cs in per_algorithm.values() for c in cs]
    if len(every) <= MAX_CURVES:
        return {id(c) for c in every}, False
    return {id(max(cs, key=lambda c: c.mean)) for cs in per_algorithm.values()}, True


# -- tables ---------------------------------------------------------------------------------
def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.12g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value, sort_keys=True)
    return str(value)


def _write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows([_fmt(v) for v in row] for row in rows)
    return path


def _seeds(values: Iterable[Any]) -> str:
    return ";".join(_fmt(v) for v in values)


def write_runs(runs: Sequence[Run], path: Path) -> Path:
    header = ("path", "task", "agent", "algorithm", "configuration", "seed", "status",
              "episodes", "total_steps", "performance", "final_10_mean", "excluded")
    rows = ((r.path, r.task, r.agent, r.algorithm, r.configuration, r.seed, r.status,
             r.episodes, r.total_steps, r.performance, r.final_mean, r.excluded) for r in runs)
    return _write_csv(path, header, rows)


def write_configurations(configs: Sequence[Configuration], path: Path) -> Path:
    """One row per configuration: task, algorithm, configuration, the hyper-parameters (union
    of names, prefixed ``hp_`` only where a name is one of the table's own columns), runs,
    performance, stderr and seeds."""
    fixed = ("task", "algorithm", "configuration", "runs", "performance", "stderr", "seeds")
    names = sorted({k for c in configs for k in c.hyperparameters})
    columns = [f"hp_{n}" if n in fixed else n for n in names]
    header = (*fixed[:3], *columns, *fixed[3:])
    rows = ((c.task, c.algorithm, c.configuration, *(c.hyperparameters.get(n) for n in names),
             len(c.runs), c.mean, c.stderr, _seeds(c.seeds)) for c in configs)
    return _write_csv(path, header, rows)


def write_references(levels: dict[str, dict[str, Configuration]], path: Path) -> Path:
    header = ("task", "agent", "runs", "performance", "stderr", "seeds")
    rows = ((task, agent, len(c.runs), c.mean, c.stderr, _seeds(c.seeds))
            for task, agents in levels.items() for agent, c in agents.items())
    return _write_csv(path, header, rows)


def write_consistency(results: Sequence[Consistency], path: Path) -> Path:
    header = ("algorithm", "task_a", "task_b", "n", "pearson_r", "pearson_p", "spearman_rho",
              "spearman_p", "configurations")
    rows = ((r.algorithm, r.task_a, r.task_b, len(r.labels), r.pearson_r, r.pearson_p,
             r.spearman_rho, r.spearman_p, ";".join(r.labels)) for r in results)
    return _write_csv(path, header, rows)


def write_curves(curves: Sequence[Curve], shown: set[int], edges: np.ndarray,
                 path: Path) -> Path:
    header = ("task", "algorithm", "configuration", "shown", "bin", "step_start", "step_end",
              "runs", "mean_return", "stderr")
    rows = ((cv.config.task, cv.config.algorithm, cv.config.configuration,
             id(cv.config) in shown, i, edges[i], edges[i + 1], int(cv.count[i]),
             float(cv.mean[i]), float(cv.stderr[i]))
            for cv in curves for i in range(len(cv.mean)))
    return _write_csv(path, header, rows)


# -- figures --------------------------------------------------------------------------------
def safe_name(name: str) -> str:
    """``name`` usable in a file name: runs of characters other than letters, digits, ``.``,
    ``_`` and ``-`` become ``_`` (``DXL-Reacher`` stays, ``UR Reacher/2`` -> ``UR_Reacher_2``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "unnamed"


def _figure(ncols: int = 1, width: float = 6.4, height: float = 4.8, **kw):
    """A Figure on the Agg canvas (no pyplot, no screen) and its axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols if ncols > 1 else width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False, **kw)[0]
    return fig, axes


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    return path


def _draw_levels(ax, levels: dict[str, Configuration], *, dashed: bool = False) -> None:
    """The reference agents' levels as labelled horizontal lines."""
    for i, (agent, c) in enumerate(levels.items()):
        ax.axhline(c.mean, color=f"C{(i + 3) % 10}", ls="--" if dashed else "-", lw=1.2,
                   label=f"{agent} ({c.mean:.4g})")


def box_figure(task: str, per_algorithm: dict[str, list[Configuration]],
               levels: dict[str, Configuration], path: Path) -> Path:
    """One box per algorithm of its configurations' performance, each configuration a dot."""
    fig, (ax,) = _figure()
    names = sorted(per_algorithm)
    data = [[c.mean for c in per_algorithm[a]] for a in names]
    positions = np.arange(1, len(names) + 1)
    ax.boxplot(data, positions=positions, widths=0.5, showfliers=False)
    rng = np.random.default_rng(0)
    for x, values in zip(positions, data):
        ax.scatter(x + rng.uniform(-0.12, 0.12, len(values)), values, s=12, color="C0",
                   alpha=0.7, zorder=3)
    ax.set_xticks(positions, [f"{a}\n({len(v)} configs)" for a, v in zip(names, data)])
    _draw_levels(ax, levels)
    if levels:
        ax.legend(loc="best", fontsize="small")
    ax.set_ylabel("performance (mean episodic return)")
    ax.set_title(f"{task}: performance per configuration")
    return _save(fig, path)


def sorted_figure(task: str, per_algorithm: dict[str, list[Configuration]],
                  levels: dict[str, Configuration], path: Path) -> Path:
    """A panel per algorithm: its configurations, best first, with standard-error bars where
    a configuration has several runs."""
    names = sorted(per_algorithm)
    fig, axes = _figure(len(names), width=max(4.0, 6.4 if len(names) == 1 else 4.8),
                        sharey=True)
    for ax, algorithm in zip(axes, names):
        configs = sorted(per_algorithm[algorithm], key=lambda c: -c.mean)
        x = np.arange(1, len(configs) + 1)
        means = np.asarray([c.mean for c in configs])
        errs = np.asarray([c.stderr for c in configs])
        ax.plot(x, means, "o", color="C0", ms=4)
        several = np.isfinite(errs)
        if several.any():
            ax.errorbar(x[several], means[several], yerr=errs[several], fmt="none",
                        ecolor="C0", capsize=2)
        if len(configs) <= 40:
            ax.set_xticks(x, [c.configuration for c in configs], rotation=90,
                          fontsize="x-small")
        _draw_levels(ax, levels)
        ax.set_title(algorithm)
        ax.set_xlabel("configuration (sorted by performance)")
    axes[0].set_ylabel("performance (mean episodic return)")
    if levels:
        axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(f"{task}: configurations sorted by performance")
    return _save(fig, path)


def consistency_figure(result: Consistency, path: Path) -> Path:
    """Task A on the left, task B on the right (each on its own scale), each configuration a
    line from its performance on A to its performance on B; coloured by its rank on A."""
    from matplotlib import colormaps
    from matplotlib.ticker import MaxNLocator

    fig, (ax,) = _figure(width=5.0, height=6.0)
    a, b = np.asarray(result.a), np.asarray(result.b)
    na, nb = _unit(a), _unit(b)
    cmap = colormaps["viridis"]
    order = np.argsort(np.argsort(-a))
    for i, label in enumerate(result.labels):
        color = cmap(order[i] / max(len(a) - 1, 1))
        ax.plot([0, 1], [na[i], nb[i]], "-o", color=color, ms=4, lw=1.2)
        if len(a) <= 15:
            ax.annotate(label, (0, na[i]), xytext=(-4, 0), textcoords="offset points",
                        ha="right", va="center", fontsize="x-small")
    twin = ax.twinx()
    for axis, values in ((ax, a), (twin, b)):
        axis.set_ylim(-0.05, 1.05)
        ticks = MaxNLocator(6).tick_values(values.min(), values.max())
        ticks = ticks[(ticks >= values.min()) & (ticks <= values.max())]
        axis.set_yticks(_unit(ticks, values), [f"{t:.4g}" for t in ticks])
    ax.set_xlim(-0.35, 1.15)
    ax.set_xticks([0, 1], [result.task_a, result.task_b])
    ax.set_ylabel(f"performance on {result.task_a}")
    twin.set_ylabel(f"performance on {result.task_b}")
    ax.set_title(f"{result.algorithm}: {result.task_a} vs {result.task_b}\n"
                 f"n={len(a)}, Spearman rho={result.spearman_rho:.3g}, "
                 f"Pearson r={result.pearson_r:.3g}", fontsize="medium")
    return _save(fig, path)


def _unit(values: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """``values`` mapped linearly so that ``scale``'s range (default: their own) is [0, 1]."""
    ref = values if scale is None else scale
    lo, span = float(np.min(ref)), float(np.ptp(ref))
    return (np.asarray(values, dtype=float) - lo) / (span if span > 0 else 1.0)


def curves_figure(task: str, curves: Sequence[Curve], shown: set[int], best_only: bool,
                  counts: dict[str, int], edges: np.ndarray, levels: dict[str, Configuration],
                  path: Path) -> Path:
    """Mean return over runs per step bin, with a shaded standard-error band; the reference
    agents' levels dashed."""
    fig, (ax,) = _figure(width=7.0)
    centers = (edges[:-1] + edges[1:]) / 2
    picked = [cv for cv in curves if id(cv.config) in shown]
    for i, cv in enumerate(picked):
        c = cv.config
        label = (f"{c.algorithm} (best of {counts[c.algorithm]}: {c.configuration})"
                 if best_only else f"{c.algorithm} {c.configuration}")
        ax.plot(centers, cv.mean, color=f"C{i % 10}", label=f"{label}, {len(c.runs)} runs")
        ax.fill_between(centers, cv.mean - cv.stderr, cv.mean + cv.stderr,
                        color=f"C{i % 10}", alpha=0.25, lw=0)
    for j, (agent, c) in enumerate(levels.items()):
        ax.axhline(c.mean, color=f"C{(len(picked) + j) % 10}", ls="--", lw=1.2,
                   label=f"{agent} ({c.mean:.4g})")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return")
    note = "; best configuration per algorithm" if best_only else ""
    ax.set_title(f"{task}: learning curves\n(mean ± standard error over runs{note})",
                 fontsize="medium")
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


# -- the report -----------------------------------------------------------------------------
def write_report(paths: Sequence[Path], out: Path, *,
                 reference_agents: Sequence[str] | None = None,
                 warn: Warn = log.warning) -> list[Path]:
    """Read every run directory under ``paths`` and write the tables and figures into ``out``
    (created). Returns the files written. Raises ConfigError for bad input (a missing path, no
    run directory, a malformed ``run.json`` or ``episodes.csv``)."""
    runs = load_runs(paths, warn)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    learning, reference = split_runs(runs, reference_agents)
    for name in sorted(set(reference_agents or ()) - {r.agent for r in reference}):
        warn(f"reference agent {name!r}: no run to draw")
    configs = configurations(learning, warn)
    levels = reference_levels(reference)
    written = [write_runs(runs, out / "runs.csv")]
    if configs:
        written.append(write_configurations(configs, out / "configurations.csv"))
    if levels:
        written.append(write_references(levels, out / "references.csv"))
    tasks = by_task(configs)
    for task in sorted(tasks):
        written += _task_outputs(task, tasks[task], levels.get(task, {}), out)
    written += _consistency_outputs(consistency(configs), out)
    return written


def _task_outputs(task: str, per_algorithm: dict[str, list[Configuration]],
                  levels: dict[str, Configuration], out: Path) -> list[Path]:
    name = safe_name(task)
    written = [box_figure(task, per_algorithm, levels, out / f"box_{name}.png"),
               sorted_figure(task, per_algorithm, levels, out / f"sorted_{name}.png")]
    every = [c for cs in per_algorithm.values() for c in cs]
    edges = step_edges([r for c in every for r in c.runs])
    if len(edges) < 2:
        return written
    curves = [curve(c, edges) for c in every]
    shown, best_only = shown_curves(per_algorithm)
    counts = {a: len(cs) for a, cs in per_algorithm.items()}
    written.append(write_curves(curves, shown, edges, out / f"curves_{name}.csv"))
    written.append(curves_figure(task, curves, shown, best_only, counts, edges, levels,
                                 out / f"curves_{name}.png"))
    return written


def _consistency_outputs(results: Sequence[Consistency], out: Path) -> list[Path]:
    if not results:
        return []
    written = [write_consistency(results, out / "consistency.csv")]
    for r in results:
        name = f"consistency_{safe_name(r.algorithm)}_{safe_name(r.task_a)}_vs_" \
               f"{safe_name(r.task_b)}.png"
        written.append(consistency_figure(r, out / name))
    return written


# -- command line ---------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2 through the CLI, not argparse's
        raise ConfigError("report arguments", USAGE.removeprefix("taskforge report "), message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="taskforge report", description="The study's tables and figures from run "
                "directories (searched recursively).")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default: DIR/report for one DIR, else ./report)")
    p.add_argument("--reference-agent", dest="reference_agents", action="extend", nargs="+",
                   default=None, metavar="NAME",
                   help="agents drawn as reference levels (default: every non-learning agent);"
                        " repeatable, or comma-separated")
    return p


def main(args: list[str]) -> int:
    """``taskforge report <dir>... [--out DIR] [--reference-agent NAME ...]``: write the
    report and print one line per file written. Bad input raises ConfigError."""
    try:
        ns = _parser().parse_args(args)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    out = ns.out or (ns.dirs[0] / "report" if len(ns.dirs) == 1 else Path("report"))
    refs = [n for item in ns.reference_agents or () for n in item.split(",") if n] or None
    for path in write_report(ns.dirs, out, reference_agents=refs, warn=_warn_stderr):
        print(path)
    return 0


def _warn_stderr(message: str) -> None:
    print(f"taskforge: warning: {message}", file=sys.stderr)


class ReportCallback(Callback):
    """A Hydra callback writing the report of a multirun sweep into ``<sweep dir>/report``
    when every job has returned::

        hydra:
          callbacks:
            report:
              _target_: taskforge.report.ReportCallback

    ``out`` (relative to the sweep directory) and ``reference_agents`` are optional. It never
    raises: a failure is logged as a warning, the sweep's runs stay as they are.
    """

    def __init__(self, out: str | None = None, reference_agents: Sequence[str] | None = None):
        self.out = out
        self.reference_agents = list(reference_agents) if reference_agents else None

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        try:
            sweep = Path(str(config.hydra.sweep.dir))
            out = sweep / (self.out or "report")
            written = write_report([sweep], out, reference_agents=self.reference_agents)
            log.info("report: %d files written to %s", len(written), out)
        except Exception as exc:
            log.warning("report of the sweep not written: %s: %s", type(exc).__name__, exc)
