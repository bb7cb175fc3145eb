"""The ``taskforge`` command.

::

    taskforge run [hydra overrides...]     run an agent on a task (a Hydra app; -m for sweeps)
    taskforge check [overrides...]         print the resolved task without opening a device
    taskforge report <dir>... [--out DIR]  figures (PNG) and tables (CSV) from run directories
    taskforge plugins                      list every registered part and where it comes from
    taskforge sim <robot> [options...]     run a robot's protocol-speaking simulator

Invalid configuration exits with status 2 and one line naming the key path; a device failure
exits with status 1 and one line naming the port.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from taskforge.errors import ConfigError, TaskforgeError

USAGE = __doc__.split("::", 1)[1].split("Invalid", 1)[0].strip("\n")
SIMULATORS = {"dxl": "taskforge.devices.dxl.server", "ur5": "taskforge.devices.ur.server",
              "create2": "taskforge.devices.create2.server"}
SIM_ENTRY_POINTS = "taskforge.simulators"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print("usage:\n" + USAGE)
        return 0 if args else 2
    command, rest = args[0], args[1:]
    handlers = {"run": cmd_run, "check": cmd_check, "plugins": cmd_plugins, "sim": cmd_sim,
                "report": cmd_report}
    if command not in handlers:
        return _fail(ConfigError("command", "one of " + ", ".join(handlers), command), 2)
    try:
        return handlers[command](rest)
    except ConfigError as exc:
        return _fail(exc, 2)
    except TaskforgeError as exc:
        return _fail(exc, 1)
    except KeyboardInterrupt:
        print("taskforge: interrupted", file=sys.stderr)
        return 130


def _fail(exc: Exception, code: int) -> int:
    print(f"taskforge: error: {exc}", file=sys.stderr)
    return code


# -- check ----------------------------------------------------------------------------------
def cmd_check(args: list[str]) -> int:
    from taskforge.config import load_config
    from taskforge.describe import describe_task
    from taskforge.run import prepare

    prep = prepare(load_config(_overrides(args)))
    print(describe_task(prep.task))
    print(describe_agent(prep))
    return 0


def describe_agent(prep) -> str:
    """The agent's lines of ``taskforge check``: its type, and a learner's resolved values."""
    name = prep.config.get("agent", {}).get("type")
    algorithm = getattr(prep.agent_cls, "algorithm", None)
    if prep.resolved is None:
        return f"agent: {name}"
    values, label = prep.resolved
    shown = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                      for k, v in values.items())
    return f"agent: {name} ({algorithm}, configuration {label})\n  {shown}"


# -- run ------------------------------------------------------------------------------------
def cmd_run(args: list[str]) -> int:
    from taskforge.config import load_config
    from taskforge.run import prepare

    if any(a.startswith("resume=") for a in args):
        return _resume(args)
    multirun = any(a in ("-m", "--multirun") for a in args)
    from taskforge.config import check_hydra_untouched

    check_hydra_untouched([a for a in args if not a.startswith("-")])
    if not multirun:
        prepare(load_config(_overrides(args)))  # exit 2 before Hydra starts anything
    from taskforge.config import normalize_overrides
    from taskforge.hydra_app import launch

    return launch(normalize_overrides(args))


def _resume(args: list[str]) -> int:
    """``taskforge run resume=DIR [steps=N ...]``: continue a run in its own directory (no
    Hydra output directory: the run's files are the ones continued)."""
    from pathlib import Path

    from taskforge.hydra_app import report_end
    from taskforge.run import execute, prepare, resume_config

    if any(a in ("-m", "--multirun") for a in args):
        raise ConfigError("arguments", "no -m with resume= (a resume continues one run)", "-m")
    target = next(a for a in args if a.startswith("resume=")).partition("=")[2]
    run_dir = Path(target)
    cfg, choices = resume_config(run_dir, _overrides(args))
    prep = prepare(cfg, choices=choices)
    try:
        report_end(execute(prep, run_dir, resume=True))
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def _overrides(args: list[str]) -> list[str]:
    """Plain ``key=value`` overrides (Hydra's own flags and ``hydra.*`` keys left out)."""
    out = []
    for a in args:
        if a.startswith("-"):
            raise ConfigError("arguments", "key=value overrides", a) if a not in (
                "-m", "--multirun") else ConfigError("arguments", "no -m for check", a)
        if "=" not in a:
            raise ConfigError("arguments", "key=value overrides (e.g. task=dxl_reacher)", a)
        if not a.lstrip("+~").startswith("hydra."):
            out.append(a)
    return out


# -- report ---------------------------------------------------------------------------------
def cmd_report(args: list[str]) -> int:
    from taskforge.report import main as report_main

    return report_main(args)


# -- plugins --------------------------------------------------------------------------------
def cmd_plugins(args: list[str]) -> int:
    from taskforge.registry import REGISTRY

    if args:
        raise ConfigError("plugins", "no arguments", " ".join(args))
    rows = [(e.kind, e.name, e.origin) for e in REGISTRY.all()] + simulator_rows()
    w_kind = max(len("kind"), *(len(k) for k, _, _ in rows))
    w_name = max(len("name"), *(len(n) for _, n, _ in rows))
    print(f"{'kind':<{w_kind}}  {'name':<{w_name}}  origin")
    for kind, name, origin in rows:
        print(f"{kind:<{w_kind}}  {name:<{w_name}}  {origin}")
    for f in REGISTRY.failures:
        print(f"failed: entry point {f.entry_point!r} of {f.distribution}: {f.error}")
    return 0


# -- sim ------------------------------------------------------------------------------------
def cmd_sim(args: list[str]) -> int:
    import importlib

    sims = simulators()
    if not args or args[0].startswith("-"):
        from taskforge.errors import UnknownNameError

        raise UnknownNameError("sim", "simulator", args[0] if args else "", sims)
    name = args[0]
    if name not in sims:
        from taskforge.errors import UnknownNameError
        from taskforge.registry import plugin_hint

        raise UnknownNameError("sim", "simulator", name, sims, hint=plugin_hint(name, sims))
    target = sims[name]
    module_name, _, attr = target.partition(":")
    try:
        entry = importlib.import_module(module_name)
        for part in (attr or "main").split("."):
            entry = getattr(entry, part)
    except Exception as exc:  # a broken plugin: one line, exit 1
        from taskforge.errors import PluginError

        raise PluginError(f"simulator {name!r} ({target}) failed to load: "
                          f"{type(exc).__name__}: {exc}") from exc
    return int(entry(args[1:]) or 0)


def simulator_rows() -> list[tuple[str, str, str]]:
    """``taskforge sim`` names for ``taskforge plugins``: (``simulator``, name, origin)."""
    import importlib.metadata as md

    rows = [("simulator", name, "built-in") for name in SIMULATORS]
    for ep in md.entry_points(group=SIM_ENTRY_POINTS):
        if ep.name not in SIMULATORS:
            dist = f"{ep.dist.name} {ep.dist.version}" if ep.dist is not None else "unknown"
            rows.append(("simulator", ep.name, dist))
    return rows


def simulators() -> dict[str, str]:
    """Simulator name -> ``module[:function]``, built-in and from plugins."""
    import importlib.metadata as md

    out = dict(SIMULATORS)
    for ep in md.entry_points(group=SIM_ENTRY_POINTS):
        out.setdefault(ep.name, ep.value)
    return out


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
