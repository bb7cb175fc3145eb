"""Loading configs with Hydra's compose API, and the run-level params.

Hydra errors (an unknown task or agent, a bad override) become ConfigError with the list of what
exists and the closest match, so the CLI can print one line and exit 2.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

from taskforge.errors import ConfigError, UnknownNameError
from taskforge.params import param

CONFIG_MODULE = "taskforge.conf"
GROUPS = ("task", "agent")


@dataclass(frozen=True)
class RunParams:
    """The run-level keys of the root config."""

    clock: Literal["sim", "wall"] = param("sim")
    steps: int = param(5000, ge=1, doc="environment steps; the run ends at the first episode "
                       "end from there (no partial episode)")
    seed: int = param(0, ge=0, le=2**31 - 1)
    progress: bool = param(True)
    checkpoint_every: int = param(5000, ge=1, doc="steps between checkpoints (each taken at "
                                  "the first episode end after a multiple)")
    keep_checkpoints: int = param(2, ge=1, doc="newest checkpoints kept")
    tensorboard: bool = param(True, doc="write TensorBoard events under tb/")
    resume: str | None = param(None, doc="a run directory to continue (taskforge run "
                               "resume=DIR)")


@contextlib.contextmanager
def _hydra() -> Iterator[None]:
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        yield  # inside a Hydra app: its search path already includes ours
        return
    with initialize_config_module(config_module=CONFIG_MODULE, version_base=None):
        yield


def group_options(group: str) -> list[str]:
    """Names of the configs in ``group`` (task files, agent files) on Hydra's search path."""
    from hydra.core.global_hydra import GlobalHydra

    with _hydra():
        loader = GlobalHydra.instance().config_loader()
        return sorted(loader.get_group_options(group))


def normalize_overrides(overrides: Sequence[str]) -> list[str]:
    """Let ``task.<key>=v`` and ``agent.<key>=v`` set keys a file leaves at their defaults.

    Hydra refuses to override a key the YAML does not spell out unless it is written
    ``++key=v``. Task and agent keys are validated against the parts' params dataclasses
    afterwards (unknown keys are refused there, with the closest match), so they are passed as
    ``++`` overrides; run-level keys stay strict.
    """
    out = []
    for item in overrides:
        key, eq, value = item.partition("=")
        if eq:  # list indices as in error messages, task.observations[0].type, are .0. to Hydra
            item = re.sub(r"\[(\d+)\]", r".\1", key) + eq + value
        if re.match(r"(task|agent)\.[^=]+=", item):
            item = "++" + item
        out.append(item)
    return out


def load_config(overrides: Sequence[str] = ()):
    """Compose the root config with command-line style ``overrides``; ConfigError if invalid."""
    from hydra import compose
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    overrides = normalize_overrides(overrides)
    with _hydra():
        _check_group_choices(overrides)
        try:
            return compose(config_name="config", overrides=overrides)
        except (HydraException, OmegaConfBaseException) as exc:
            error = _hydra_error(exc)
        except TypeError as exc:  # OmegaConf cannot delete a list item (~task.rewards.0)
            error = ConfigError("overrides", "overrides Hydra can apply", hint=str(exc))
        raise _unknown_key(error, overrides) or error


#: Hydra settings that a task or agent file must leave as the root config and the command line
#: set them: Hydra builds its callbacks and launchers at start-up, before taskforge validates
#: anything, so a task file (``# @package _global_``) must not be able to name them.
HYDRA_GUARDED = ("callbacks", "launcher", "sweeper", "searchpath", "run", "sweep", "job_logging",
                 "hydra_logging", "output_subdir")


def check_hydra_untouched(overrides: Sequence[str]) -> None:
    """Refuse a task or agent file (each choice of a sweep too) that changes Hydra's own
    settings or ``hydra.job.env_set``; ConfigError naming the group and the setting."""
    from hydra import compose
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    overrides = normalize_overrides(overrides)
    choices: dict[str, list[str]] = {}
    plain = []
    for item in overrides:
        key, eq, value = item.lstrip("+").partition("=")
        if key in GROUPS and eq:
            choices[key] = value.split(",")
        elif not ("," in value or value.startswith(("range(", "choice(", "glob(", "interval("))):
            plain.append(item)

    def guarded(extra: list[str]) -> dict:
        cfg = compose(config_name="config", overrides=[*plain, *extra], return_hydra_config=True)
        hydra = OmegaConf.to_container(cfg.hydra, resolve=False)
        out = {k: hydra.get(k) for k in HYDRA_GUARDED}
        out["job.env_set"] = hydra.get("job", {}).get("env_set")
        return out

    with _hydra():
        try:
            base = guarded([])
            for group, values in choices.items():
                for value in values:
                    got = guarded([f"{group}={value}"])
                    changed = sorted(k for k in got if got[k] != base[k])
                    if changed:
                        raise ConfigError(group, f"a {group} file that leaves Hydra's settings "
                                          "alone", f"{value} sets hydra.{changed[0]}",
                                          hint="a task or agent file is data; it cannot "
                                          "configure Hydra (callbacks, launchers...)")
        except (HydraException, OmegaConfBaseException):
            return  # load_config reports an invalid override, with its key path


def _check_group_choices(overrides: list[str]) -> None:
    for item in overrides:
        m = re.fullmatch(r"\+?(task|agent)=([^,\s]+)", item)
        if m:
            group, choice = m.groups()
            known = group_options(group)
            if choice not in known:
                hint = "is a plugin that provides it installed?" if group == "task" else ""
                raise UnknownNameError(group, f"{group} config", choice, known, hint=hint)


def _hydra_error(exc: Exception) -> ConfigError:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    key = getattr(exc, "full_key", None) or "overrides"
    m = re.search(r"Key '([^']+)' is not in struct", text) or re.search(
        r"Could not override '([^']+)'", text)
    if m:
        key = m.group(1)
    m = re.search(r"Error merging override \+*([^=\s]+)=", text)
    if m:  # e.g. an index past the end of a list
        key = re.sub(r"\.(\d+)(?=\.|$)", r"[\1]", m.group(1))
        return ConfigError(key, "a key or list index that exists in the task", hint=text)
    return ConfigError(str(key), "a valid override", hint=text)


def _unknown_key(error: ConfigError, overrides: list[str]) -> ConfigError | None:
    """For an override of a key that does not exist: the keys that do, and the closest."""
    from hydra import compose
    from omegaconf import DictConfig, OmegaConf

    key = error.path
    rest = [o for o in overrides if not o.startswith(f"{key}=")]
    try:
        cfg = compose(config_name="config", overrides=rest)
    except Exception:
        return None
    parent, _, leaf = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if not isinstance(node, DictConfig) or leaf in node:
        return None
    keys = [str(k) for k in node if not (parent == "" and k == "hydra")]
    return UnknownNameError(key, "key", leaf, keys, hint=f"use +{key}=... to add a new key")


def run_params(cfg) -> RunParams:
    """The validated run-level params of a composed root config."""
    from omegaconf import OmegaConf

    from taskforge.params import build_params

    data = OmegaConf.to_container(cfg, resolve=False)
    keys = {k: v for k, v in data.items() if k not in (*GROUPS, "hydra")}
    return build_params(RunParams, keys, "")


def load_task(name: str = "dxl_reacher", overrides: Sequence[str] = ()):
    """Compose and validate task ``name`` (with ``task.``-prefixed overrides) into a Task."""
    from taskforge.compose import compose_task

    cfg = load_config([f"task={name}", *overrides])
    return compose_task(cfg.task)
