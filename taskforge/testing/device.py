"""The device contract: :class:`DeviceContract` and :func:`check_device` (see
:mod:`taskforge.testing` for how a plugin adopts it and what each clause checks)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import pickle
import time
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import numpy as np

from taskforge.errors import ConfigError, DeviceError, TaskforgeError
from taskforge.testing._common import (
    TIME_LIMIT,
    _bounded,
    _check_fields_tuple,
    _fail,
    _inside,
    _is_number,
    _limited,
    _show,
    _skip,
)

#: The device name and YAML key path the device checks build under.
DEVICE_NAME = "dev"
DEVICE_PATH = f"task.devices.{DEVICE_NAME}"
_BAD_KEY = "no_such_parameter_xyz"
_SPECIALS = (math.nan, math.inf, -math.inf, 1e300, -1e300)

Command = tuple
#: ``serve_observed(device)``: a context manager yielding ``(device reached through a server,
#: received)``, ``received()`` being the commands the device side got so far, oldest first.
ServeObserved = Callable[[Any], contextlib.AbstractContextManager]


class RoundTrip(NamedTuple):
    """One codec round trip: ``back(there(value))`` must equal ``value`` (``equal(a, b)`` if
    given, else ``==``). ``value`` is bytes for a decode-then-encode trip, or an object (a
    packet, a command) for an encode-then-decode trip. A plain 3-tuple works as well.

    ``checked``: the frame carries a checksum or CRC and a length, so the decoder must raise
    ProtocolError on every truncated, extended or bit-flipped copy (a decoder that returns for
    one has accepted a corrupt frame). Set it False for a format without them (UR's real-time
    messages): corrupted copies must then only return or raise ProtocolError."""

    value: Any
    there: Callable[[Any], Any]
    back: Callable[[Any], Any]
    label: str = ""
    equal: Callable[[Any, Any], bool] | None = None
    checked: bool = True



# =============================================================================================
# building a device as the composer does
# =============================================================================================
def make_device(device_type: str, config: Mapping[str, Any] | None = None, *,
                name: str = DEVICE_NAME) -> Any:
    """Build device ``device_type`` from its YAML mapping ``config`` exactly as the composer
    builds a task's device (registry lookup, ``build_params`` at ``task.devices.<name>``,
    ``Device.validate``). Raises what the composer raises (ConfigError with the key path)."""
    from taskforge.params import build_params
    from taskforge.registry import REGISTRY

    path = f"task.devices.{name}"
    data = dict(config or {})
    given = data.pop("type", device_type)
    if given != device_type:
        _fail(f"config names type {given!r} but device_type is {device_type!r}")
    cls = REGISTRY.get("device", device_type, f"{path}.type")
    params = build_params(cls.Params, data, path, ("type",))
    device = cls(params, name=name)
    device.validate(path)
    return device


def _device(device_type: str, config: Mapping[str, Any] | None) -> Any:
    try:
        return make_device(device_type, config)
    except ConfigError as exc:
        _fail(f"{device_type}: the contract's config does not validate: {exc}")


def _expect_config_error(device_type: str, config: dict, path: str, what: str) -> None:
    try:
        make_device(device_type, config)
    except ConfigError as exc:
        if exc.path != path:
            _fail(f"{device_type}: {what} raised ConfigError at {exc.path!r}, expected the key "
                  f"path {path!r} ({exc})")
        return
    except Exception as exc:
        _fail(f"{device_type}: {what} raised {type(exc).__name__}: {exc}, expected a "
              f"ConfigError naming {path!r}")
    _fail(f"{device_type}: {what} was accepted; expected a ConfigError naming {path!r}")


def _nested_params(params_cls: type) -> list[str]:
    """Names of the ``Params`` fields that are themselves parameter dataclasses."""
    hints = typing.get_type_hints(params_cls)
    return [f.name for f in dataclasses.fields(params_cls)
            if f.init and dataclasses.is_dataclass(hints.get(f.name))]


# =============================================================================================
# 1. registration and params
# =============================================================================================
def check_device_registration(device_type: str, config: Mapping[str, Any] | None = None) -> None:
    """The device registers, its Params validate ``config``, bad keys are ConfigErrors naming
    their key path, and the device pickles (clause 1)."""
    from taskforge.devices.base import Device
    from taskforge.errors import UnknownNameError
    from taskforge.registry import REGISTRY

    try:
        cls = REGISTRY.get("device", device_type)
    except UnknownNameError as exc:
        _fail(f"device {device_type!r} is not registered ({exc}); a plugin registers it with "
              "@taskforge.registry.register('device', name) in a module its entry point "
              "(group 'taskforge.plugins', named after the device) loads")
    if not (isinstance(cls, type) and issubclass(cls, Device)):
        _fail(f"{device_type}: registered {cls!r} is not a taskforge.devices.base.Device")
    config = {k: v for k, v in dict(config or {}).items() if k != "type"}
    device = _device(device_type, config)
    if device.name != DEVICE_NAME or not isinstance(device.transport, str):
        _fail(f"{device_type}: Device.__init__ must keep name and params (name "
              f"{device.name!r}, transport {device.transport!r})")
    if not device.rw_cycle > 0:
        _fail(f"{device_type}: rw_cycle {device.rw_cycle!r} is not positive")
    _expect_config_error(device_type, {**config, _BAD_KEY: 1}, f"{DEVICE_PATH}.{_BAD_KEY}",
                         f"the unknown key {_BAD_KEY!r}")
    for sub in _nested_params(cls.Params):
        nested = config.get(sub) or {}
        if not isinstance(nested, Mapping):
            continue
        _expect_config_error(device_type, {**config, sub: {**nested, _BAD_KEY: 1}},
                             f"{DEVICE_PATH}.{sub}.{_BAD_KEY}", f"the unknown key {sub}.{_BAD_KEY}")
    for value, what in (("fast", "rw_cycle 'fast' (not a number)"),
                        (-1.0, "rw_cycle -1 (out of range)")):
        _expect_config_error(device_type, {**config, "rw_cycle": value}, f"{DEVICE_PATH}.rw_cycle",
                             what)
    try:
        copy = pickle.loads(pickle.dumps(device))
    except Exception as exc:
        _fail(f"{device_type}: the device does not pickle ({type(exc).__name__}: {exc}); the "
              "wall clock sends it to its device-loop process with the spawn start method")
    if copy.params != device.params or type(copy) is not type(device):
        _fail(f"{device_type}: an unpickled copy differs from the device ({copy.params!r})")
    text = device.describe()
    if not isinstance(text, str) or not text.strip():
        _fail(f"{device_type}: describe() must return one non-empty line, got {text!r}")


# =============================================================================================
# 2. declared fields, safe and hold commands
# =============================================================================================
def _check_specs(device_type: str, specs: Any, what: str) -> None:
    from taskforge.devices.base import FieldSpec

    if not isinstance(specs, tuple) or not specs:
        _fail(f"{device_type}: {what} must be a non-empty tuple of FieldSpec, got {specs!r}")
    names = []
    for spec in specs:
        if not isinstance(spec, FieldSpec):
            _fail(f"{device_type}: {what} holds {spec!r}, not a FieldSpec")
        if not isinstance(spec.name, str) or not spec.name.isidentifier():
            _fail(f"{device_type}: {what}: name {spec.name!r} is not an identifier (task files "
                  "name fields)")
        if not isinstance(spec.unit, str):
            _fail(f"{device_type}: {what}: {spec.name}: unit {spec.unit!r} is not a string")
        if not (_is_number(spec.low) and _is_number(spec.high) and spec.low <= spec.high):
            _fail(f"{device_type}: {what}: {spec.name}: bounds [{spec.low!r}, {spec.high!r}] are "
                  "not numbers with low <= high")
        names.append(spec.name)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        _fail(f"{device_type}: {what} repeat the names {dup}")


def _check_stat_keys(device_type: str, keys: Any) -> None:
    """``stat_keys``: the driver counters beyond the standard ones, as the runtime can carry."""
    from taskforge.runtime.shm import ChannelLayout

    if not isinstance(keys, tuple):
        _fail(f"{device_type}: stat_keys must be a tuple of counter names, got {keys!r}")
    try:
        ChannelLayout(1, 1, 1, keys)
    except ValueError as exc:
        _fail(f"{device_type}: stat_keys: {exc}")


def _filter(device: Any, command: Command, packet: tuple | None) -> Command:
    return tuple(device.filter(tuple(command), packet))


def _same(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(float(x) == float(y) for x, y in zip(a, b))


def check_device_fields(device_type: str, config: Mapping[str, Any] | None = None, *,
                        seed: int = 0) -> None:
    """Packet and command fields, limits, and the safe and hold commands (clause 2)."""
    device = _device(device_type, config)
    cls = type(device)
    _check_specs(device_type, cls.packet_fields, "packet_fields")
    _check_specs(device_type, cls.command_fields, "command_fields")
    if cls.schedule not in ("polled", "streamed"):
        _fail(f"{device_type}: schedule must be 'polled' or 'streamed', not {cls.schedule!r}")
    _check_stat_keys(device_type, getattr(cls, "stat_keys", ()))
    for k, spec in enumerate(cls.packet_fields):
        if device.field_index(spec.name) != k + 1:
            _fail(f"{device_type}: field_index({spec.name!r}) is "
                  f"{device.field_index(spec.name)}, expected {k + 1} (0 is the timestamp)")
        lim = device.field_limit(spec.name)
        if not (isinstance(lim, tuple) and len(lim) == 2 and lim[0] <= lim[1]):
            _fail(f"{device_type}: field_limit({spec.name!r}) = {lim!r} is not (low, high)")
    for spec in cls.command_fields:
        lim = device.command_limit(spec.name)
        if lim is None:
            continue
        if not (isinstance(lim, tuple) and len(lim) == 2 and lim[0] <= lim[1]):
            _fail(f"{device_type}: command_limit({spec.name!r}) = {lim!r} is not (low, high)")
        if not (_inside(lim[0], spec.low, spec.high) and _inside(lim[1], spec.low, spec.high)):
            _fail(f"{device_type}: command_limit({spec.name!r}) = {lim!r} leaves the field's "
                  f"bounds [{spec.low:g}, {spec.high:g}]")
    specs = cls.command_fields
    safe = _check_fields_tuple(device_type, device.safe_command(), specs, "safe_command()")
    hold = _check_fields_tuple(device_type, device.hold_command(), specs, "hold_command()")
    if not _same(safe, device.safe_command()):
        _fail(f"{device_type}: safe_command() changes between calls")
    sim = device.make_sim(np.random.default_rng(seed))
    first = (0.0, *_check_fields_tuple(device_type, sim.sense(), cls.packet_fields,
                                       "the simulator's first packet (sense())"))
    for name, command in (("safe_command()", safe), ("hold_command()", hold)):
        for packet, where in ((None, "no packet yet"), (first, "the simulator's first packet")):
            out = _check_fields_tuple(device_type, _filter(device, command, packet), specs,
                                      f"filter({name}) with {where}")
            if not (_same(out, command) or _same(out, safe)):
                _fail(f"{device_type}: the safety filter turns {name} {_show(command)} into "
                      f"{_show(out)} with {where}; it must pass it unchanged or make it the "
                      f"safe command {_show(safe)}")


# =============================================================================================
# 3. the in-process simulator
# =============================================================================================
def _run_sim(device: Any, seed: int, commands: Sequence[Command], owner: str) -> list[tuple]:
    """Step a fresh simulator as SimRuntime does: filter against the newest packet, one
    read-write cycle per command; return the packets ``(t, *fields)``, checked."""
    from taskforge.devices.base import SimDevice

    sim = device.make_sim(np.random.default_rng(seed))
    if not isinstance(sim, SimDevice):
        _fail(f"{owner}: make_sim() returned {type(sim).__name__}, not a SimDevice")
    specs = type(device).packet_fields
    rw = device.rw_cycle
    try:
        fields = sim.sense()
    except NotImplementedError:
        _fail(f"{owner}: SimDevice.sense() is not implemented; the simulated clock reads the "
              "first packet with it")
    packets = [(0.0, *_check_fields_tuple(owner, fields, specs, "sense() before any step"))]
    for k, command in enumerate(commands, 1):
        cmd = _filter(device, command, packets[-1])
        fields = sim.step(cmd, rw)
        packets.append((k * rw, *_check_fields_tuple(
            owner, fields, specs, f"step {k} (filtered command {_show(cmd)})")))
    return packets


def check_device_sim(device_type: str, config: Mapping[str, Any] | None = None, *,
                     seed: int = 0, cycles: int = 200) -> None:
    """The in-process simulator: declared fields, finite, in bounds, deterministic for a seed,
    under the safe command and filtered random commands (clause 3)."""
    device = _device(device_type, config)
    safe = tuple(device.safe_command())
    _run_sim(device, seed, [safe] * cycles, f"{device_type} simulator under the safe command")
    rng = np.random.default_rng(seed)
    moving = [c for c in _random_commands(device, rng, 2 * cycles) if _finite(c)][:cycles]
    owner = f"{device_type} simulator under filtered random commands"
    a = _run_sim(device, seed, moving, owner)
    b = _run_sim(device, seed, moving, owner)
    for k, (p, q) in enumerate(zip(a, b)):
        if p != q:
            diff = [s.name for s, x, y in zip(type(device).packet_fields, p[1:], q[1:]) if x != y]
            _fail(f"{device_type}: two simulators made with seed {seed} differ at cycle {k} "
                  f"in {diff}: make_sim must draw randomness only from the rng it is given")


# =============================================================================================
# 4. the safety filter
# =============================================================================================
def _finite(command: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in command)


def _limits(device: Any) -> list[tuple[float, float]]:
    out = []
    for spec in type(device).command_fields:
        lim = device.command_limit(spec.name)
        out.append((float(lim[0]), float(lim[1])) if lim is not None
                   else (float(spec.low), float(spec.high)))
    return out


def _random_commands(device: Any, rng: np.random.Generator, n: int) -> list[Command]:
    """Commands of five kinds, in turn: all fields within their limits; all within the
    physical bounds widened by half their span; the safe or hold command with one field drawn
    widely; with one field special (NaN, +-inf, +-1e300); within limits with one special. Half
    of them have their values rounded to integers (mode fields are small integers)."""
    specs = type(device).command_fields
    limits = _limits(device)
    bases = (tuple(device.safe_command()), tuple(device.hold_command()))

    def wide(i: int) -> float:
        lo, hi = specs[i].low, specs[i].high
        span = (hi - lo) if math.isfinite(hi - lo) else 2e6
        lo = lo if math.isfinite(lo) else -1e6
        return float(rng.uniform(lo - span / 2, lo + 1.5 * span))

    out: list[Command] = []
    m = len(specs)
    for k in range(n):
        kind = k % 5
        base = list(bases[int(rng.integers(2))])
        if kind in (0, 4):
            values = [float(rng.uniform(lo, hi)) if hi > lo else lo for lo, hi in limits]
        elif kind == 1:
            values = [wide(i) for i in range(m)]
        else:
            values = base
            if kind == 2:
                i = int(rng.integers(m))
                values[i] = wide(i)
        if rng.random() < 0.5:
            values = [float(round(v)) for v in values]
        if kind in (3, 4):
            values[int(rng.integers(m))] = _SPECIALS[int(rng.integers(len(_SPECIALS)))]
        out.append(tuple(values))
    return out


def _random_packets(device: Any, rng: np.random.Generator, n: int) -> list[tuple]:
    specs = type(device).packet_fields
    out = []
    for _ in range(n):
        fields = []
        for s in specs:
            lo = s.low if math.isfinite(s.low) else -1e6
            hi = s.high if math.isfinite(s.high) else 1e6
            v = float(rng.uniform(lo, hi))
            fields.append(float(round(v)) if rng.random() < 0.5 else v)
        out.append((0.0, *fields))
    return out


def check_device_filter(device_type: str, config: Mapping[str, Any] | None = None, *,
                        seed: int = 0, commands: int = 300,
                        ignored_fields: Callable[[Command], Iterable[str]] | None = None) -> None:
    """The filter never passes a command outside the limits; NaN/inf never pass (clause 4).

    ``ignored_fields(command)``: names of the fields of a filtered ``command`` that the device
    ignores (e.g. the wheel speeds of a Seek Dock); their values are not checked against the
    limits (they must still be finite). Default: every field is checked."""
    device = _device(device_type, config)
    specs = type(device).command_fields
    limits = _limits(device)
    safe = tuple(float(v) for v in device.safe_command())
    hold = tuple(float(v) for v in device.hold_command())
    rng = np.random.default_rng(seed)
    drive = [c for c in _random_commands(device, rng, 2 * commands) if _finite(c)][:commands]
    sim_packets = _run_sim(device, seed, drive, f"{device_type} simulator")
    packets: list[tuple | None] = [None, *sim_packets[:: max(1, len(sim_packets) // 50)],
                                   *_random_packets(device, rng, 50)]
    for k, command in enumerate(_random_commands(device, rng, commands)):
        packet = packets[k % len(packets)]
        where = "no packet" if packet is None else f"packet {_show(packet[1:])}"
        try:
            out = _filter(device, command, packet)
        except (TaskforgeError, ValueError) as exc:
            wild = not _finite(command) or not all(
                _inside(float(v), s.low, s.high) for v, s in zip(command, specs))
            if wild:
                continue  # an error for an impossible command is an acceptable answer
            _fail(f"{device_type}: the filter raised {type(exc).__name__}: {exc} for the "
                  f"in-bounds command {_show(command)} with {where}; it must return a command")
        except Exception as exc:
            _fail(f"{device_type}: the filter raised {type(exc).__name__}: {exc} for "
                  f"{_show(command)} with {where}")
        if len(out) != len(specs) or not all(_is_number(v) for v in out):
            _fail(f"{device_type}: filter({_show(command)}) returned {out!r}: not one number "
                  f"per command field")
        if not _finite(out):
            _fail(f"{device_type}: filter({_show(command)}) with {where} passed a non-finite "
                  f"value: {_show(out)}")
        again = _filter(device, command, packet)
        if not _same(out, again):
            _fail(f"{device_type}: the filter is not a function of its inputs: "
                  f"{_show(command)} with {where} gave {_show(out)}, then {_show(again)}")
        if _same(out, safe):
            continue
        skip = set(ignored_fields(out)) if ignored_fields is not None else set()
        for i, (spec, (lo, hi)) in enumerate(zip(specs, limits)):
            v = float(out[i])
            if v in (safe[i], hold[i]) or spec.name in skip:
                continue
            if not (_inside(v, spec.low, spec.high) and _inside(v, lo, hi)):
                _fail(f"{device_type}: the filter passed {spec.name} = {v!r} {spec.unit}, outside "
                      f"its limit [{lo:g}, {hi:g}] (physical [{spec.low:g}, {spec.high:g}]): "
                      f"{_show(command)} -> {_show(out)} with {where}")


# =============================================================================================
# 5. through the protocol server
# =============================================================================================
@contextlib.contextmanager
def _serve(device: Any, device_type: str) -> Iterator[Any]:
    """``device.serve()``, with a hint when the device has no protocol server."""
    with contextlib.ExitStack() as stack:
        try:
            served = stack.enter_context(device.serve())
        except ConfigError as exc:
            _fail(f"{device_type}: serve() raised {exc}; a device without a protocol server "
                  "sets wall = False in its contract (or passes wall=False to check_device)")
        except DeviceError as exc:
            _fail(f"{device_type}: its protocol server did not start: {exc}")
        yield served


def _served_copy(device: Any, served: Any, device_type: str) -> Any:
    """What a spawn-ed device loop gets: an unpickled copy of the served device."""
    if type(served) is not type(device):
        _fail(f"{device_type}: serve() yielded a {type(served).__name__}, not a "
              f"{type(device).__name__}")
    if served.is_sim:
        _fail(f"{device_type}: the device serve() yields must reach the server through a real "
              f"transport, not 'sim' (got {served.transport!r})")
    try:
        return pickle.loads(pickle.dumps(served))
    except Exception as exc:
        _fail(f"{device_type}: the served device does not pickle ({type(exc).__name__}: {exc})")


def _wall_device(device_type: str, config: Mapping[str, Any] | None) -> Any:
    device = _device(device_type, config)
    if not device.is_sim:
        _fail(f"{device_type}: the wall checks run against the device's protocol server: leave "
              f"transport at 'sim' (got {device.transport!r})")
    return device


def _open(driver: Any, owner: str, timeout: float) -> None:
    from taskforge.devices.base import Driver

    if not isinstance(driver, Driver):
        _fail(f"{owner}: make_driver() returned {type(driver).__name__}, not a Driver")
    _bounded(f"{owner}: driver.open()", driver.open, timeout=timeout)


def _cycles(device: Any, driver: Any, command: Command | None, n: int, owner: str,
            timeout: float, *, until: Callable[[list[tuple]], bool] | None = None,
            latest: tuple | None = None) -> list[tuple]:
    """Up to ``n`` read-write cycles (polled devices paced at their rw cycle), stopping early
    once ``until(packets)`` holds; the packets, checked. ``command`` None: the hold command."""
    specs = type(device).packet_fields
    packets: list[tuple] = []
    start = time.monotonic()
    for k in range(n):
        if until is not None and until(packets):
            break
        if device.schedule == "polled":
            delay = start + k * device.rw_cycle - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        cmd = _filter(device, command if command is not None else device.hold_command(), latest)
        before = time.monotonic()
        fields = _bounded(f"{owner}: driver.exchange()", driver.exchange, cmd, timeout=timeout)
        after = time.monotonic()
        if fields is None:
            continue
        values = _check_fields_tuple(owner, fields, specs, f"packet of cycle {k} from the driver")
        rx = float(getattr(driver, "rx_time", 0.0) or 0.0)
        if rx and not before - 1e-3 <= rx <= after + 1e-3:
            _fail(f"{owner}: driver.rx_time {rx:.6f} is not the packet's arrival "
                  f"(time.monotonic() was {before:.6f}..{after:.6f} during the exchange)")
        latest = (rx or after, *values)
        packets.append(latest)
    return packets


def _check_driver_state(driver: Any, owner: str) -> None:
    port = getattr(driver, "port", "?")
    if not isinstance(port, str) or not port or port == "?":
        _fail(f"{owner}: driver.port must name the transport (errors and telemetry show it), "
              f"got {port!r}")
    stats = getattr(driver, "stats", None)
    if not isinstance(stats, Mapping) or not all(
            isinstance(k, str) and isinstance(v, (int, np.integer)) and not isinstance(v, bool)
            for k, v in stats.items()):
        _fail(f"{owner}: driver.stats must be a mapping of counter name -> int, got {stats!r}")


def _quietly(what: str, fn: Callable[[], Any], timeout: float) -> None:
    try:
        _bounded(what, fn, timeout=timeout)
    except AssertionError:
        raise
    except Exception as exc:
        _fail(f"{what} raised {type(exc).__name__}: {exc}; it must never raise (it runs on "
              "the way out of every failure)")


def _expect_device_error(what: str, fn: Callable[[], Any], port: str, timeout: float) -> None:
    try:
        _bounded(what, fn, timeout=timeout)
    except DeviceError as exc:
        if port not in (exc.port, str(exc)) and port not in str(exc):
            _fail(f"{what} raised DeviceError {exc} that does not name the port {port!r}")
        return
    except AssertionError:
        raise
    except Exception as exc:
        _fail(f"{what} raised {type(exc).__name__}: {exc}; expected a "
              f"taskforge.errors.DeviceError naming the port {port!r}")
    _fail(f"{what} returned; expected a taskforge.errors.DeviceError naming the port {port!r}")


def check_wall_lifecycle(device_type: str, config: Mapping[str, Any] | None = None, *,
                         cycles: int = 20, timeout: float = 10.0) -> None:
    """open twice, packets of the declared fields, close twice, exchange after close is a
    DeviceError, through ``Device.serve()`` and the real driver (clause 5)."""
    device = _wall_device(device_type, config)
    owner = f"{device_type} through serve()"
    with _serve(device, device_type) as served:
        loop_device = _served_copy(device, served, device_type)
        driver = loop_device.make_driver()
        try:
            _open(driver, owner, timeout)
            _bounded(f"{owner}: a second driver.open()", driver.open, timeout=timeout)
            # a loaded machine may cost a polled device a few timeouts: up to 10x the cycles
            packets = _cycles(loop_device, driver, None, 10 * cycles, owner, timeout,
                              until=lambda got: len(got) >= cycles)
            if len(packets) < cycles:
                _fail(f"{owner}: only {len(packets)} of {10 * cycles} read-write cycles gave a "
                      f"packet on a clean line (stats {getattr(driver, 'stats', None)})")
            _check_driver_state(driver, owner)
            port = driver.port
            _quietly(f"{owner}: driver.close()", driver.close, timeout)
            _quietly(f"{owner}: a second driver.close()", driver.close, timeout)
            _quietly(f"{owner}: driver.send_safe() after close()", driver.send_safe, timeout)
            _expect_device_error(f"{owner}: driver.exchange() after close()",
                                 lambda: driver.exchange(tuple(device.safe_command())), port,
                                 timeout)
        finally:
            with contextlib.suppress(Exception):
                _bounded(f"{owner}: driver.close()", driver.close, timeout=timeout)
        _check_spawned(served, device_type, cycles, timeout)


def check_wall_matches_sim(device_type: str, config: Mapping[str, Any] | None = None, *,
                           unmatched_fields: Iterable[str] = (), tolerance: float = 0.02,
                           seed: int = 0, cycles: int = 10, timeout: float = 10.0) -> None:
    """The driver's packets mean what the simulator's mean (clause 5): at rest under the hold
    command, each field the real driver reads through ``Device.serve()`` (the median of
    ``cycles`` packets) equals the in-process simulator's at its initial state, within
    ``tolerance`` of the field's declared span. This catches fields out of order or in other
    units, which the bounds alone let pass. ``unmatched_fields`` are fields that differ by
    nature between the two (a clock, a noisy sensor)."""
    device = _wall_device(device_type, config)
    specs = type(device).packet_fields
    skip = set(unmatched_fields)
    unknown = skip - {f.name for f in specs}
    if unknown:
        _fail(f"{device_type}: unmatched_fields names no packet field: {sorted(unknown)}")
    expected = _sim_at_rest(device, seed, device_type)
    owner = f"{device_type} through serve()"
    with _serve(device, device_type) as served:
        loop_device = _served_copy(device, served, device_type)
        driver = loop_device.make_driver()
        try:
            _open(driver, owner, timeout)
            packets = _cycles(loop_device, driver, None, 10 * cycles, owner, timeout,
                              until=lambda got: len(got) >= cycles)
        finally:
            with contextlib.suppress(Exception):
                _bounded(f"{owner}: driver.close()", driver.close, timeout=timeout)
    if len(packets) < cycles:
        _fail(f"{owner}: only {len(packets)} packets to compare with the simulator's")
    for k, spec in enumerate(specs):
        if spec.name in skip:
            continue
        got = float(np.median([p[k + 1] for p in packets]))
        want = float(expected[k])
        span = spec.high - spec.low
        tol = tolerance * (span if math.isfinite(span) and span > 0 else max(1.0, abs(want)))
        if not abs(got - want) <= tol:
            _fail(f"{owner}: field {spec.name} reads {got:.6g} {spec.unit} through the driver, "
                  f"{want:.6g} in the simulator at the same state (tolerance {tol:.3g}): fields "
                  f"out of order or in other units? (list fields that differ by nature, a "
                  f"clock or a noisy sensor, in unmatched_fields)")


def _sim_at_rest(device: Any, seed: int, device_type: str) -> tuple:
    sim = device.make_sim(np.random.default_rng(seed))
    try:
        fields = sim.sense()
    except NotImplementedError:
        fields = sim.step(tuple(device.hold_command()), 0.0)
    if len(fields) != len(type(device).packet_fields):
        _fail(f"{device_type}: the simulator gave {len(fields)} fields, the device declares "
              f"{len(type(device).packet_fields)}")
    return tuple(fields)


def _spawned_probe(device: Any, cycles: int, conn: Any) -> None:
    """Body of the spawn-ed process of :func:`_check_spawned` (module level: importable)."""
    try:
        driver = device.make_driver()
        try:
            driver.open()
            packets = []
            for _ in range(10 * cycles):
                fields = driver.exchange(tuple(device.hold_command()))
                if fields is not None:
                    packets.append(tuple(fields))
                if len(packets) >= cycles:
                    break
        finally:
            driver.close()
        conn.send(("ok", packets))
    except BaseException as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _check_spawned(served: Any, device_type: str, cycles: int, timeout: float) -> None:
    """The served device, sent to a ``spawn``-ed process as the wall clock sends it to its
    device loop, opens its driver there, reads packets of the declared fields and closes."""
    import multiprocessing

    owner = f"{device_type} in a spawn-ed process"
    ctx = multiprocessing.get_context("spawn")
    mine, theirs = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_spawned_probe, args=(served, cycles, theirs),
                       name="taskforge.testing probe", daemon=True)
    try:
        proc.start()
        theirs.close()
        if not mine.poll(2 * timeout):  # the child's imports, then bounded driver calls
            _fail(f"{owner}: no result within {2 * timeout:g} s (exit code {proc.exitcode})")
        try:
            status, value = mine.recv()
        except EOFError:
            proc.join(timeout)
            _fail(f"{owner}: the process ended without a result (exit code {proc.exitcode}, "
                  "see its traceback above); is the device importable in a fresh interpreter "
                  "(not defined in __main__ or a function), and does a script that calls the "
                  "checks guard them with if __name__ == '__main__': (spawn re-imports it)?")
        if status != "ok":
            _fail(f"{owner}: {value}")
        if not value:
            _fail(f"{owner}: no packet in {10 * cycles} read-write cycles")
        for packet in value:
            _check_fields_tuple(owner, packet, type(served).packet_fields, "a packet")
        proc.join(timeout)
    finally:
        mine.close()
        if proc.is_alive():
            proc.kill()
            proc.join(timeout)


def check_wall_dead_transport(device_type: str, config: Mapping[str, Any] | None = None, *,
                              timeout: float = 10.0) -> None:
    """The server stops under an open driver: DeviceError naming the port, in bounded time, on
    exchange and on a new open; send_safe and close do not raise (clause 5)."""
    device = _wall_device(device_type, config)
    owner = f"{device_type} with its server stopped"
    driver = reopen = None
    try:
        with _serve(device, device_type) as served:
            loop_device = _served_copy(device, served, device_type)
            driver = loop_device.make_driver()
            _open(driver, owner, timeout)
            if not _cycles(loop_device, driver, None, 50, owner, timeout, until=bool):
                _fail(f"{owner}: no packet in 50 cycles before the server was stopped")
            port = driver.port
        # The server is gone; the open driver still holds its end of the transport.
        reopen = loop_device.make_driver()
        _expect_device_error(f"{owner}: a new driver.open()", reopen.open, reopen.port, timeout)
        deadline = time.monotonic() + timeout
        command = tuple(device.safe_command())
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                _fail(f"{owner}: driver.exchange() kept returning for {timeout:g} s after the "
                      "server stopped; a lost transport must raise DeviceError")
            try:
                _bounded(f"{owner}: driver.exchange()", driver.exchange, command, timeout=left)
            except DeviceError as exc:
                if port not in (exc.port, str(exc)) and port not in str(exc):
                    _fail(f"{owner}: DeviceError {exc} does not name the port {port!r}")
                break
            except AssertionError:
                raise
            except Exception as exc:
                _fail(f"{owner}: driver.exchange() raised {type(exc).__name__}: {exc}; a lost "
                      f"transport must raise taskforge.errors.DeviceError naming {port!r}")
        _quietly(f"{owner}: driver.send_safe()", driver.send_safe, timeout)
        _quietly(f"{owner}: driver.close()", driver.close, timeout)
        _quietly(f"{owner}: a second driver.close()", driver.close, timeout)
    finally:
        for d in (driver, reopen):
            if d is not None:
                with contextlib.suppress(Exception):
                    _bounded(f"{owner}: driver.close()", d.close, timeout=timeout)


def _moving_command(device: Any, packet: tuple | None, seed: int) -> Command:
    """A command within the limits that the filter passes as something else than the safe
    command (so that the safe command on close is observably a change)."""
    safe = tuple(device.safe_command())
    rng = np.random.default_rng(seed)
    for c in _random_commands(device, rng, 500)[::5]:  # kind 0: within the limits
        try:
            out = _filter(device, c, packet)
        except Exception:
            continue
        if not _same(out, safe):
            return out
    return tuple(device.hold_command())


def _received_last(received: Callable[[], Sequence], want: Command, timeout: float) -> list:
    """What the device side received, once its last command is ``want`` and stays so for a
    moment (or after at most 2 s)."""
    deadline = time.monotonic() + min(timeout, 2.0)
    settled = None
    while True:
        got = [tuple(c) for c in received()]
        now = time.monotonic()
        if got and _close(got[-1], want):
            settled = settled or now + 0.05
            if now >= settled:
                return got
        else:
            settled = None
        if now > deadline:
            return got
        time.sleep(0.01)


def _close(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(
        math.isclose(float(x), float(y), rel_tol=1e-9, abs_tol=1e-9) for x, y in zip(a, b))


def check_wall_safe_command_on_close(device_type: str, config: Mapping[str, Any] | None,
                                     serve_observed: ServeObserved, *, seed: int = 0,
                                     cycles: int = 10, timeout: float = 10.0) -> None:
    """The device side receives the safe command on send_safe() and, last, on close()
    (clause 5; needs a server whose received commands can be read)."""
    device = _wall_device(device_type, config)
    safe = tuple(float(v) for v in device.safe_command())
    owner = f"{device_type} (observed server)"
    for step in ("send_safe", "close"):
        probe = serve_observed(device)
        if probe is None:
            _fail(f"{owner}: serve_observed({device!r}) returned None, not a context manager")
        with probe as (served, received):
            loop_device = _served_copy(device, served, device_type)
            driver = loop_device.make_driver()
            try:
                _open(driver, owner, timeout)
                packets = _cycles(loop_device, driver, None, 50, owner, timeout, until=bool)
                latest = packets[-1] if packets else None
                moving = _moving_command(loop_device, latest, seed)

                def moved(_: Any = None, safe: Command = safe) -> bool:
                    return any(not _close(c, safe) for c in received())

                got = _cycles(loop_device, driver, moving, cycles, owner, timeout, latest=latest)
                if not moved():  # a loaded machine: give the command more cycles to arrive
                    _cycles(loop_device, driver, moving, 9 * cycles, owner, timeout,
                            until=moved, latest=got[-1] if got else latest)
                if not moved():
                    _fail(f"{owner}: the server recorded none of the moving command "
                          f"{_show(moving)} in {10 * cycles} cycles (recorded: "
                          f"{[_show(c) for c in received()[-5:]]}); serve_observed's "
                          "received() must return the commands the device side gets, as "
                          "command tuples")
                if step == "send_safe":
                    _quietly(f"{owner}: driver.send_safe()", driver.send_safe, timeout)
                else:
                    _quietly(f"{owner}: driver.close()", driver.close, timeout)
                got = _received_last(received, safe, timeout)
                if not got or not _close(got[-1], safe):
                    _fail(f"{owner}: after driver.{step}() the device's last received command "
                          f"is {_show(got[-1]) if got else None}, not the safe command "
                          f"{_show(safe)} (last received: {[_show(c) for c in got[-3:]]})")
            finally:
                with contextlib.suppress(Exception):
                    _bounded(f"{owner}: driver.close()", driver.close, timeout=timeout)


# =============================================================================================
# 6. codec round trips
# =============================================================================================
def _short_hex(data: bytes, n: int = 24) -> str:
    text = data[:n].hex(" ")
    return text if len(data) <= n else f"{text} ... ({len(data)} bytes)"


def _mutations(data: bytes, rng: np.random.Generator, flips: int) -> Iterator[bytes]:
    n = len(data)
    for cut in sorted({0, 1, n // 2, n - 1} - {n}):
        yield data[:cut]
    yield data + b"\x00"
    for _ in range(flips if n else 0):
        i = int(rng.integers(n))
        yield data[:i] + bytes((data[i] ^ (1 << int(rng.integers(8))),)) + data[i + 1:]


def check_codec_round_trips(trips: Iterable[Any], *, owner: str = "codec", seed: int = 0,
                            flips: int = 20) -> int:
    """``back(there(value)) == value`` for each round trip; a decoder given corrupted bytes
    raises ProtocolError (or, for a ``checked=False`` format, returns or raises it) (clause 6).
    Returns the number of round trips checked."""
    rng = np.random.default_rng(seed)
    n = 0
    for k, item in enumerate(trips):
        trip = RoundTrip(*item)
        label = trip.label or f"round trip {k}"
        value = trip.value
        try:
            mid = trip.there(value)
            back = trip.back(mid)
        except Exception as exc:
            _fail(f"{owner}: {label}: {type(exc).__name__}: {exc} for {value!r}")
        equal = trip.equal or (lambda a, b: a == b)
        if not equal(back, value):
            _fail(f"{owner}: {label}: the round trip changes the value:\n  {value!r}\n  -> "
                  f"{mid!r}\n  -> {back!r}")
        n += 1
        if isinstance(value, (bytes, bytearray)):
            decoder, data = trip.there, bytes(value)
        elif isinstance(mid, (bytes, bytearray)):
            decoder, data = trip.back, bytes(mid)
        else:
            continue
        for bad in _mutations(data, rng, flips):
            try:
                decoder(bad)
            except TaskforgeError:
                continue
            except Exception as exc:
                _fail(f"{owner}: {label}: decoding corrupted bytes {_short_hex(bad)} raised "
                      f"{type(exc).__name__}: {exc}; a decoder raises "
                      "taskforge.errors.ProtocolError on bytes that are not a valid frame")
            if trip.checked:
                _fail(f"{owner}: {label}: the decoder accepted corrupted bytes "
                      f"{_short_hex(bad)} (of {_short_hex(data)}); a frame with a checksum and a "
                      "length must raise ProtocolError (RoundTrip(checked=False) for a format "
                      "without them)")
    return n


# =============================================================================================
# check_device
# =============================================================================================
def check_device(device_type: str, config: Mapping[str, Any] | None = None, *, wall: bool = True,
                 codec_round_trips: Iterable[Any] = (),
                 serve_observed: ServeObserved | None = None,
                 ignored_fields: Callable[[Command], Iterable[str]] | None = None,
                 seed: int = 0, commands: int = 300, timeout: float = 10.0,
                 time_limit: float = TIME_LIMIT, unmatched_fields: Iterable[str] = ()) -> None:
    """Run the whole device contract (see the module docstring); AssertionError on the first
    failure. ``wall=False`` skips the protocol-server checks (which start a ``spawn``-ed
    process: a script calling this needs the ``if __name__ == "__main__":`` guard, as any
    script using the wall clock does). The keyword-only extras are the
    mixin's hooks as plain values: ``codec_round_trips`` (:class:`RoundTrip` items),
    ``serve_observed`` (enables the safe-command-on-close check) and ``ignored_fields``;
    ``timeout`` bounds every driver call, ``time_limit`` each simulated-clock check."""
    check_device_registration(device_type, config)
    check_device_fields(device_type, config, seed=seed)
    _limited(time_limit, check_device_sim, device_type, config, seed=seed)
    _limited(time_limit, check_device_filter, device_type, config, seed=seed, commands=commands,
             ignored_fields=ignored_fields)
    check_codec_round_trips(codec_round_trips, owner=device_type, seed=seed)
    if wall:
        check_wall_lifecycle(device_type, config, timeout=timeout)
        check_wall_matches_sim(device_type, config, unmatched_fields=unmatched_fields,
                               seed=seed, timeout=timeout)
        check_wall_dead_transport(device_type, config, timeout=timeout)
        if serve_observed is not None:
            check_wall_safe_command_on_close(device_type, config, serve_observed, seed=seed,
                                             timeout=timeout)


class DeviceContract:
    """Mixin of the device contract: subclass it as ``Test<Something>`` in a test module.

    Class attributes:

    ``device_type``  the registered device name (required)
    ``config``       the device's YAML mapping without ``type``; ``transport`` stays ``sim``
    ``wall``         run the protocol-server checks (default True)
    ``seed``         seed of the simulators and random commands (default 0)
    ``commands``     random commands the filter gets (default 300)
    ``timeout``      bound of every driver call and of the dead-transport detection, s (10)
    ``time_limit``   bound of the simulator and filter checks, s (120)
    ``unmatched_fields``  packet fields that differ by nature between the driver's packets and
                     the simulator's at rest (a clock, a noisy sensor); the others must match

    Hooks (override in the subclass):

    :meth:`codec_round_trips`  the protocol's encode/decode pairs
    :meth:`serve_observed`     a protocol server whose received commands can be read
    :meth:`ignored_fields`     command fields a command's mode leaves unused
    """

    device_type: ClassVar[str] = ""
    config: ClassVar[Mapping[str, Any]] = {}
    wall: ClassVar[bool] = True
    seed: ClassVar[int] = 0
    commands: ClassVar[int] = 300
    timeout: ClassVar[float] = 10.0
    time_limit: ClassVar[float] = TIME_LIMIT
    unmatched_fields: ClassVar[tuple[str, ...]] = ()

    # -- hooks ----------------------------------------------------------------------------------
    def codec_round_trips(self) -> Iterable[RoundTrip | tuple]:
        """Round trips of the device's protocol module: ``(value, there, back)`` (or
        :class:`RoundTrip`) items with ``back(there(value)) == value``, e.g.
        ``(frame_bytes, decode_status, encode_again)`` or ``(packet, encode, decode)``.
        Where bytes reach a decoder, corrupted copies must raise ProtocolError. Default: none
        (the check is skipped)."""
        return ()

    def serve_observed(self, device: Any) -> contextlib.AbstractContextManager | None:
        """A context manager that starts a protocol server for ``device`` whose received
        commands can be read, and yields ``(served_device, received)``: ``served_device`` is
        ``device`` reached through that server (as ``Device.serve()`` yields it) and
        ``received()`` returns every command the device side has received so far, oldest
        first, translated to command tuples (``device.command_fields`` order; wire commands
        that carry no command tuple, e.g. a mode change, are left out). Default: None (the
        safe-command-on-close check is skipped: this hook is not overridden)."""
        return None

    def ignored_fields(self, command: Command) -> Iterable[str]:
        """Names of the fields of the filtered ``command`` that the device ignores (say, the
        joint positions of a speedj, or the wheel speeds of a Seek Dock): the filter check
        does not hold their values to the limits (only to being finite). Default: none, every
        field of every filtered command must be inside its limits."""
        return ()

    # -- plumbing -------------------------------------------------------------------------------
    def _config(self) -> dict:
        if not self.device_type:
            _fail(f"{type(self).__name__}: set device_type to a registered device name")
        return dict(self.config)

    def _wall_or_skip(self) -> None:
        if not self.wall:
            _skip(f"{self.device_type}: wall = False (no protocol server checks)")

    # -- the contract ---------------------------------------------------------------------------
    def test_registers_and_validates(self) -> None:
        check_device_registration(self.device_type, self._config())

    def test_fields_and_commands(self) -> None:
        check_device_fields(self.device_type, self._config(), seed=self.seed)

    def test_simulator(self) -> None:
        _limited(self.time_limit, check_device_sim, self.device_type, self._config(),
                 seed=self.seed)

    def test_filter_limits(self) -> None:
        _limited(self.time_limit, check_device_filter, self.device_type, self._config(),
                 seed=self.seed, commands=self.commands, ignored_fields=self.ignored_fields)

    def test_wall_lifecycle(self) -> None:
        self._wall_or_skip()
        check_wall_lifecycle(self.device_type, self._config(), timeout=self.timeout)

    def test_wall_matches_simulator(self) -> None:
        self._wall_or_skip()
        check_wall_matches_sim(self.device_type, self._config(),
                               unmatched_fields=self.unmatched_fields, seed=self.seed,
                               timeout=self.timeout)

    def test_wall_dead_transport(self) -> None:
        self._wall_or_skip()
        check_wall_dead_transport(self.device_type, self._config(), timeout=self.timeout)

    def test_wall_safe_command_on_close(self) -> None:
        self._wall_or_skip()
        config = self._config()
        if type(self).serve_observed is DeviceContract.serve_observed:
            _skip(f"{self.device_type}: no serve_observed hook (the server's received commands "
                  "cannot be read)")
        check_wall_safe_command_on_close(self.device_type, config, self.serve_observed,
                                         seed=self.seed, timeout=self.timeout)

    def test_codec_round_trips(self) -> None:
        if not check_codec_round_trips(self.codec_round_trips(), owner=self.device_type,
                                       seed=self.seed):
            _skip(f"{self.device_type}: codec_round_trips() yields nothing")


