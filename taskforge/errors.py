"""The exception hierarchy of taskforge.

Every error raised on purpose by taskforge derives from :class:`TaskforgeError` and carries the
data a user needs to act on it (a YAML key path, a port, a packet), so that the CLI can print one
readable line instead of a traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class TaskforgeError(Exception):
    """Base class of every error taskforge raises on purpose."""


NOT_GIVEN = object()


class ConfigError(TaskforgeError):
    """A task or agent configuration is invalid.

    ``path`` is the dotted YAML key path (``task.rewards.distance.weight``), ``expected`` what the
    schema wants and ``found`` what the file holds (``None`` is shown as YAML's ``null``).
    """

    def __init__(self, path: str, expected: str, found: object = NOT_GIVEN, *, hint: str = ""):
        self.path = path
        self.expected = expected
        self.found = None if found is NOT_GIVEN else found
        self.hint = hint
        msg = f"{path}: expected {expected}"
        if found is None:
            msg += ", found null"
        elif found is not NOT_GIVEN:
            msg += f", found {found!r}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)


class UnknownNameError(ConfigError):
    """A name (part, task, field, device) that is not registered or declared."""

    def __init__(self, path: str, kind: str, name: str, known: Iterable[str], *, hint: str = "",
                 registered: bool = False):
        self.kind = kind
        self.name = name
        self.known = sorted(known)
        close = difflib.get_close_matches(str(name), self.known, n=1, cutoff=0.5)
        self.suggestion = close[0] if close else None
        listing = ", ".join(self.known) if self.known else "none"
        expected = f"a {'registered' if registered else 'known'} {kind} ({listing})"
        extra = f"did you mean {self.suggestion!r}?" if self.suggestion else ""
        if hint:
            extra = f"{extra} {hint}".strip()
        super().__init__(path, expected, name, hint=extra)


class PluginError(TaskforgeError):
    """A part or plugin does not satisfy its interface, or a plugin failed to load."""

    def __init__(self, message: str, *, distribution: str | None = None):
        self.distribution = distribution
        prefix = f"plugin {distribution!r}: " if distribution else ""
        super().__init__(prefix + message)


class DeviceError(TaskforgeError):
    """A device cannot be used: transport lost, too many consecutive failures, fatal state."""

    def __init__(self, port: str, cause: str):
        self.port = port
        self.cause = cause
        super().__init__(f"device on {port}: {cause}")


class ProtocolError(TaskforgeError):
    """Bytes on a wire do not form a valid packet (bad header, checksum, length, size)."""

    def __init__(self, message: str, data: bytes = b""):
        self.data = bytes(data)
        super().__init__(message + (f" [{self.data.hex(' ')}]" if data else ""))


class ResetFailed(TaskforgeError):
    """A reset step could not bring the robot to the state the next episode needs."""


class RunStopped(TaskforgeError):
    """A run was stopped on purpose by a safety rule (temperature, protective stops...)."""
