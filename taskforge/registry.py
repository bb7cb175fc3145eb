"""The plugin registry: named parts of seven kinds, built-in or from third-party distributions.

* Built-in parts register when their package is imported; the registry imports those packages on
  the first lookup (never at ``import taskforge``).
* Third-party parts come from entry points in the group ``taskforge.plugins``. An entry point's
  name is the name of the part it provides (``dxl_x = my_plugin.devices:register``), so a lookup of
  an unknown name loads only the entry points of that name. Its value is a module (registering its
  parts on import, with :func:`register`) or a callable taking the :class:`Registry`.
* Registration checks the part's interface (subclass of the kind's base class, a ``Params``
  dataclass whose field types the validator understands) at registration time, not at first use.

A plugin that fails to load is reported with its distribution's name and does not break the other
plugins or the built-ins.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata as md
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from taskforge.errors import PluginError, UnknownNameError
from taskforge.params import check_params_class

KINDS = ("device", "observation", "reward", "termination", "target", "reset", "agent")
ENTRY_POINT_GROUP = "taskforge.plugins"
BUILTIN = "built-in"

#: Packages whose import registers the built-in parts.
_BUILTIN_MODULES = (
    "taskforge.devices.dxl.device",
    "taskforge.devices.ur.device",
    "taskforge.devices.create2.device",
    "taskforge.sensors.terms",
    "taskforge.sensors.ir",
    "taskforge.rewards.terms",
    "taskforge.rewards.terminations",
    "taskforge.rewards.docking",
    "taskforge.targets.generators",
    "taskforge.resets.steps",
    "taskforge.resets.drive",
    "taskforge.agents.scripted",
    "taskforge.agents.create2",
    "taskforge.agents.sb3",
    "taskforge.agents.soft_q",
)


@dataclass(frozen=True)
class Entry:
    """One registered part."""

    kind: str
    name: str
    cls: type
    origin: str  #: "built-in" or "<distribution> <version>"

    @property
    def doc(self) -> str:
        return (self.cls.__doc__ or "").strip().splitlines()[0] if self.cls.__doc__ else ""


@dataclass(frozen=True)
class PluginFailure:
    """An entry point that could not be loaded."""

    entry_point: str
    distribution: str
    error: str


class Registry:
    """Parts by kind and name. Use the module-level :data:`REGISTRY`."""

    def __init__(self) -> None:
        self._parts: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
        self._builtins_loaded = False
        self._loaded_eps: set[str] = set()
        self.failures: list[PluginFailure] = []
        self._origin = BUILTIN

    # -- registration -----------------------------------------------------------------------
    def register(self, kind: str, name: str) -> Callable[[type], type]:
        """Class decorator: register ``cls`` as part ``name`` of ``kind``."""

        def deco(cls: type) -> type:
            self.add(kind, name, cls)
            return cls

        return deco

    def add(self, kind: str, name: str, cls: type) -> None:
        """Register ``cls``; raise PluginError if it does not satisfy the kind's interface."""
        if kind not in KINDS:
            raise PluginError(f"unknown part kind {kind!r} (kinds: {', '.join(KINDS)})")
        if not isinstance(name, str) or not name.isidentifier():
            raise PluginError(f"{kind} name {name!r} must be an identifier")
        _check_interface(kind, name, cls)
        existing = self._parts[kind].get(name)
        if existing is not None and existing.cls is not cls:
            raise PluginError(
                f"{kind} {name!r} is already registered by {existing.origin}",
                distribution=None if self._origin == BUILTIN else self._origin,
            )
        self._parts[kind][name] = Entry(kind, name, cls, self._origin_of(cls))

    def _origin_of(self, cls: type) -> str:
        """The loading entry point's distribution, else the distribution that installed the
        class's top-level package (a plugin module imported directly, before any lookup)."""
        if self._origin != BUILTIN:
            return self._origin
        top = cls.__module__.partition(".")[0]
        find = getattr(md, "packages_distributions", None)
        dists = find().get(top, []) if find is not None and top != "taskforge" else []
        dist = _owner(dists, cls.__module__)
        return f"{dist} {md.version(dist)}" if dist else BUILTIN

    # -- lookup -----------------------------------------------------------------------------
    def get(self, kind: str, name: str, path: str = "") -> type:
        """The class of part ``name``; UnknownNameError (listing the known ones) if absent."""
        self.load_builtins()
        entry = self._parts[kind].get(name)
        if entry is None:
            self._load_entry_points(name)
            entry = self._parts[kind].get(name)
        if entry is None:  # load close matches too, so a typo of a plugin part gets a suggestion
            for close in difflib.get_close_matches(name, self._entry_point_names(), cutoff=0.5):
                self._load_entry_points(close)
            entry = self._parts[kind].get(name)  # one of them may provide it under this name
        if entry is None:
            hint = self._failure_hint(name) or plugin_hint(name, self._parts[kind])
            raise UnknownNameError(path or kind, kind, name, self._parts[kind], hint=hint,
                                   registered=True)
        return entry.cls

    def entry(self, kind: str, name: str) -> Entry:
        self.get(kind, name)
        return self._parts[kind][name]

    def names(self, kind: str) -> list[str]:
        self.load_builtins()
        return sorted(self._parts[kind])

    def all(self) -> Iterator[Entry]:
        """Every part, loading every plugin first (for ``taskforge plugins``)."""
        self.load_builtins()
        self._load_entry_points(None)
        for kind in KINDS:
            yield from (self._parts[kind][n] for n in sorted(self._parts[kind]))

    # -- loading ----------------------------------------------------------------------------
    def load_builtins(self) -> None:
        if self._builtins_loaded:
            return
        self._builtins_loaded = True
        for module in _BUILTIN_MODULES:
            importlib.import_module(module)

    def _entry_point_names(self) -> list[str]:
        return sorted({ep.name for ep in md.entry_points(group=ENTRY_POINT_GROUP)})

    def _load_entry_points(self, name: str | None) -> None:
        for ep in md.entry_points(group=ENTRY_POINT_GROUP):
            if (name is not None and ep.name != name) or _ep_key(ep) in self._loaded_eps:
                continue
            self._loaded_eps.add(_ep_key(ep))
            self._load_one(ep)

    def _load_one(self, ep: md.EntryPoint) -> None:
        dist = ep.dist.name if ep.dist is not None else "unknown distribution"
        version = ep.dist.version if ep.dist is not None else ""
        self._origin = f"{dist} {version}".strip()
        try:
            obj = ep.load()
            if isinstance(obj, type):
                raise PluginError(f"the entry point names the class {obj.__name__}; it must name "
                                  "a module that registers its parts on import, or a function "
                                  "taking the registry")
            if callable(obj):
                obj(self)
        except Exception as exc:  # a broken plugin must not break taskforge
            self.failures.append(PluginFailure(ep.name, dist, f"{type(exc).__name__}: {exc}"))
        finally:
            self._origin = BUILTIN

    def _failure_hint(self, name: str) -> str:
        for f in self.failures:
            if f.entry_point == name:
                return f"plugin {f.distribution!r} provides it but failed to load: {f.error}"
        return ""


def _owner(dists: list[str], module: str) -> str | None:
    """Of the distributions that ship a top-level package, the one with ``module``'s file (a
    namespace package such as ``hydra_plugins`` is shared by several)."""
    if len(dists) <= 1:
        return dists[0] if dists else None
    stem = module.replace(".", "/")
    for dist in dists:
        files = md.distribution(dist).files or ()
        if any(str(f) in (f"{stem}.py", f"{stem}/__init__.py") for f in files):
            return dist
    return dists[0]


def plugin_hint(name: str, known) -> str:
    """For a name that is no typo of a known one: perhaps its plugin is not installed."""
    if difflib.get_close_matches(name, list(known), n=1, cutoff=0.5):  # as UnknownNameError
        return ""
    return "is a plugin that provides it installed?"


def _ep_key(ep: md.EntryPoint) -> str:
    return f"{ep.name}={ep.value}"


def _check_interface(kind: str, name: str, cls: Any) -> None:
    base = _base_class(kind)
    owner = f"{kind} {name!r}"
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise PluginError(f"{owner}: must be a subclass of {base.__module__}.{base.__name__}")
    params = getattr(cls, "Params", None)
    if params is None:
        raise PluginError(f"{owner}: has no Params dataclass")
    check_params_class(params, owner)
    missing = sorted(getattr(cls, "__abstractmethods__", ()))
    if missing:
        raise PluginError(f"{owner}: does not implement {', '.join(missing)}")


def _base_class(kind: str) -> type:
    if kind == "device":
        from taskforge.devices.base import Device

        return Device
    if kind == "agent":
        from taskforge.agents.base import Agent

        return Agent
    from taskforge import parts

    return {
        "observation": parts.ObservationTerm,
        "reward": parts.RewardTerm,
        "termination": parts.TerminationTerm,
        "target": parts.Target,
        "reset": parts.ResetStep,
    }[kind]


REGISTRY = Registry()
register = REGISTRY.register
