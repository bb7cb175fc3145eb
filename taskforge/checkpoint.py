"""Checkpoints of a run and the files a resume has to repair.

A checkpoint is a directory ``checkpoints/step-<steps>/`` holding ``state.json`` (the run's
counters) and ``agent/`` (what the agent's ``save`` wrote). It is written under a temporary name
and renamed into place, then ``checkpoints/latest`` (one line: the directory's name) is replaced
atomically, so a process killed at any instant leaves either the old or the new checkpoint, never
half of one. Checkpoints are taken only at episode boundaries, so ``episodes.csv`` rows up to the
checkpoint's episode count are exactly the episodes the saved agent has seen; a resume moves later
rows (episodes the killed process ran after its last checkpoint) to ``episodes.discarded.csv``,
keeping them, and continues from the checkpoint with the next episode number.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

CHECKPOINTS = "checkpoints"
LATEST = "latest"


@dataclass
class Counters:
    """The run's progress, as a checkpoint stores it."""

    steps: int = 0  #: environment steps in finished episodes
    episodes: int = 0  #: finished episodes (rows of episodes.csv)
    segment: int = 0  #: checkpoints taken; the env is re-seeded from (seed, segment)
    clock_s: float = 0.0  #: runtime-clock seconds of the finished segments
    wall_s: float = 0.0  #: wall seconds of the finished segments
    pauses: int = 0  #: learning-update pauses
    pause_s: float = 0.0  #: their total wall time
    pause_max_s: float = 0.0

    @classmethod
    def from_dict(cls, data: dict) -> Counters:
        return cls(**{k: data[k] for k in asdict(cls()) if k in data})


def write_checkpoint(run_dir: Path, counters: Counters, save_agent: Callable[[Path], None],
                     keep: int = 2) -> Path:
    """Write a checkpoint atomically (see the module docstring); keep the newest ``keep``."""
    root = run_dir / CHECKPOINTS
    root.mkdir(exist_ok=True)
    name = f"step-{counters.steps:010d}"
    tmp = root / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "agent").mkdir(parents=True)
    save_agent(tmp / "agent")
    write_text(tmp / "state.json", json.dumps(asdict(counters), indent=1))
    _sync_tree(tmp)
    final = root / name
    if final.exists():  # the same step count again (a resume that finished nothing new)
        shutil.rmtree(final)
    os.replace(tmp, final)
    write_text(root / LATEST, name + "\n")
    _prune(root, keep, name)
    return final


def latest_checkpoint(run_dir: Path) -> tuple[Path, Counters] | None:
    """The newest complete checkpoint of ``run_dir`` and its counters, or None. If the
    ``latest`` pointer names a checkpoint that is gone or unreadable, the newest readable
    ``step-*`` directory is used instead."""
    root = run_dir / CHECKPOINTS
    pointer = root / LATEST
    if not pointer.exists():
        return None
    named = root / pointer.read_text().strip()
    kept = sorted((p for p in root.glob("step-*") if p.is_dir()), reverse=True)
    for path in [named, *kept]:
        try:
            data = json.loads((path / "state.json").read_text())
        except (OSError, ValueError):
            continue
        return path, Counters.from_dict(data)
    from taskforge.errors import ConfigError

    raise ConfigError("resume", f"a readable checkpoint under {root}", pointer.read_text().strip())


def _sync_tree(root: Path) -> None:
    """fsync every file below ``root`` and the directories themselves."""
    for path in sorted(root.rglob("*"), key=lambda q: len(q.parts), reverse=True):
        _fsync(path)
    _fsync(root)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _prune(root: Path, keep: int, current: str) -> None:
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-"))
    for old in done[:-keep] if keep > 0 else done:
        if old.name != current:
            shutil.rmtree(old, ignore_errors=True)
    for tmp in root.glob(".tmp-*"):  # left by a process killed while writing
        if tmp.name != f".tmp-{current}":
            shutil.rmtree(tmp, ignore_errors=True)


def write_text(path: Path, text: str) -> None:
    """Replace ``path`` atomically with ``text`` (written and synced under a temporary name)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path: Path, data: dict) -> None:
    """``path`` replaced atomically with ``data`` as JSON."""
    write_text(path, json.dumps(data, indent=2, default=str))


def truncate_episodes(csv_path: Path, episodes: int, columns: tuple[str, ...]) -> int:
    """Keep the header and the first ``episodes`` rows of ``csv_path``; append any later rows
    (and a partial last line) to ``episodes.discarded.csv`` beside it. Returns how many rows
    moved. A missing file is created with its header."""
    if not csv_path.exists():
        with csv_path.open("w", newline="") as fh:
            csv.writer(fh).writerow(columns)
        return 0
    with csv_path.open(newline="") as fh:
        text = fh.read()
    lines = [line + "\n" for line in text.split("\n")]  # rows end in \n, nothing else
    if lines[-1] == "\n":
        lines.pop()  # the file ended with a complete row
    head, body = lines[:1] or [",".join(columns) + "\n"], lines[1:]  # a cut row: discarded
    if len(body) < episodes:
        from taskforge.errors import ConfigError

        raise ConfigError(str(csv_path), f"at least the checkpoint's {episodes} episode rows",
                          f"{len(body)} rows", hint="the file lost rows the checkpoint counts; "
                          "restore it from a backup, or start the run again")
    keep, extra = body[:episodes], body[episodes:]
    if extra:
        discarded = csv_path.with_name("episodes.discarded.csv")
        new = not discarded.exists()
        with discarded.open("a", newline="") as fh:
            if new:
                fh.write(head[0])
            fh.writelines(extra)
    write_text(csv_path, "".join(head + keep))
    return len(extra)
