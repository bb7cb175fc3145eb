"""The conformance kit: contract tests that every device plugin and every task adopts.

A plugin's tests adopt the kit in a few lines. Subclass :class:`DeviceContract` (one class per
device type) and :class:`TaskContract` (one per task file) in a ``test_*.py`` module: pytest
collects the inherited ``test_*`` methods, one test per contract clause::

    # tests/test_contract.py of a plugin that registers the device "dxl_x" and ships the
    # task config "dxl_reacher_p2"
    import contextlib
    import dataclasses
    from taskforge.testing import DeviceContract, RoundTrip, TaskContract

    class TestDxlX(DeviceContract):
        device_type = "dxl_x"                      # a registered device name
        config = {"id": 1, "rw_cycle": 0.01}       # its YAML mapping, without 'type'
        # wall = False                             # no protocol server: skip the wall checks

        def codec_round_trips(self):               # optional: the protocol's encode/decode
            from my_plugin import protocol
            frame = protocol.encode_status(1, 0, bytes(8))
            yield RoundTrip(frame, protocol.decode_status,
                            lambda s: protocol.encode_status(s.id, s.error, s.params))

        @contextlib.contextmanager
        def serve_observed(self, device):          # optional: what the device side received
            from my_plugin.server import Server
            with Server() as server:               # e.g. the server class behind serve()
                served = type(device)(dataclasses.replace(
                    device.params, transport=f"serial://{server.path}"), name=device.name)
                yield served, lambda: [(ma,) for _, ma in server.commands]

    class TestReacherP2(TaskContract):
        task = "dxl_reacher_p2"                    # a task config on Hydra's search path
        overrides = ()                             # e.g. ("task.timing.episode=1.0",)
        steps = 200                                # cover at least one whole episode

taskforge's own devices and tasks adopt it the same way in ``tests/test_conformance.py``.

Outside pytest the same checks are plain functions that raise :class:`AssertionError` with a
message naming what failed: :func:`check_device` and :func:`check_task`.

What the device contract checks (:class:`DeviceContract`)
    1. ``test_registers_and_validates``: the device type is registered as a
       :class:`~taskforge.devices.base.Device`; its ``Params`` validate ``config`` as the
       composer does (``build_params`` at ``task.devices.dev``, then ``Device.validate``); an
       unknown key, at the top and inside every nested mapping (``limits``, ``sim``...), and a
       wrong ``rw_cycle`` are a :class:`~taskforge.errors.ConfigError` naming the key path; the
       device pickles (the wall clock sends it to its loop process under ``spawn``).
    2. ``test_fields_and_commands``: ``packet_fields`` and ``command_fields`` are non-empty
       tuples of :class:`~taskforge.devices.base.FieldSpec` with unique identifier names and
       ``low <= high``; ``field_index`` agrees; ``command_limit``/``field_limit`` are ranges
       inside the physical bounds; ``safe_command()`` and ``hold_command()`` have one finite
       value per command field, inside its bounds, and the safety filter passes them
       unchanged (or turns them into the safe command), with and without a packet.
    3. ``test_simulator``: ``make_sim(rng)`` gives a :class:`~taskforge.devices.base.SimDevice`
       whose ``sense()`` and ``step()`` return exactly one finite value per packet field,
       inside the declared bounds, while it is stepped with the safe command and with filtered
       random commands, one read-write cycle at a time as the simulated clock does; two
       simulators made with the same seed give identical packets.
    4. ``test_filter_limits``: a few hundred random commands (within and beyond the limits,
       integers for mode fields, NaN, +-inf, +-1e300), against no packet, the simulator's
       packets and random packets within the declared bounds: the filter returns one finite
       value per command field, each inside its physical bounds and its ``command_limit`` or
       equal to the safe or hold command's value for that field (a field that command leaves
       alone, e.g. the zero joint positions of a UR5 speedj, or one the
       :meth:`DeviceContract.ignored_fields` hook names for that command); the same inputs
       give the same output. It may raise (a ``TaskforgeError`` or ``ValueError``) only for a
       command with a non-finite or out-of-bounds value; a NaN is never passed through.
    5. Through the protocol server (``Device.serve()`` and the real driver from
       ``make_driver()`` of an unpickled copy, as in a ``spawn``-ed device loop), skipped with
       ``wall = False``; every driver call is bounded by ``timeout`` seconds:

       * ``test_wall_lifecycle``: ``open()`` twice, read-write cycles whose packets have
         exactly the declared fields (finite, in bounds; ``rx_time`` 0 or the arrival time,
         ``stats`` a mapping of counters, ``port`` named), ``close()`` twice, ``send_safe()``
         after close does not raise, ``exchange()`` after close raises ``DeviceError``; then
         the served device, sent to a ``spawn``-ed process as the wall clock sends it to its
         device loop, opens its driver there, reads packets of the declared fields and closes;
       * ``test_wall_dead_transport``: with the server stopped under an open driver, a new
         driver's ``open()`` and the open driver's ``exchange()`` raise ``DeviceError`` naming
         the driver's port within ``timeout`` seconds (not a hang, never a packet forever);
         ``send_safe()`` and ``close()`` on the dead transport do not raise;
       * ``test_wall_safe_command_on_close``: only with the :meth:`DeviceContract.serve_observed`
         hook (a server whose received commands can be read): after a few cycles of a moving
         command, the device side receives the safe command on ``send_safe()`` and, last, on
         ``close()``.
    6. ``test_codec_round_trips``: for each ``(value, there, back)`` of
       :meth:`DeviceContract.codec_round_trips`, ``back(there(value)) == value``; where bytes go
       into a decoder, truncated, extended and bit-flipped copies make it return or raise
       :class:`~taskforge.errors.ProtocolError` (any ``TaskforgeError``), never another
       exception. Skipped when the hook yields nothing.

What the task contract checks (:class:`TaskContract`)
    * ``test_composes``: ``taskforge.config.load_task(task, overrides)`` composes; the
      observation layout is contiguous with one name and one bound per element; the
      TimedEnv's ``observation_space`` is the float32 box of the layout's bounds and its
      ``action_space`` the ``[-1, 1]`` box of the actions;
    * ``test_random_steps``: ``steps`` random-action steps on the simulated clock (resetting
      at each episode end): every observation is inside ``observation_space`` (a failure
      names the element), rewards and reward terms are finite and sum to the reward, packet
      ages are finite, and every episode ends by ``task.timing.steps`` steps (a warning if
      ``steps`` never reached an episode's end);
    * ``test_check_env``: ``gymnasium.utils.env_checker.check_env`` passes, without warnings;
    * ``test_deterministic``: two envs with the same seed and actions give identical
      observations, rewards and episode ends, and ``reset(seed)`` repeats the first
      observation.

Everything here is bounded in time, and the servers, drivers and envs the checks start are
stopped before they return. Importing this module does not import pytest (only the mixins'
skips do). The kit lives in :mod:`taskforge.testing.device` and
:mod:`taskforge.testing.task`; everything public is re-exported here. For fuzzing a frame
parser with hypothesis, :func:`taskforge.testing.fuzz.mutate_pieces` damages a stream of encoded
packets the way a bad line does (taskforge's own codecs and the example plugin's use it).
"""

from taskforge.testing._common import TIME_LIMIT
from taskforge.testing.device import (
    DEVICE_NAME,
    DEVICE_PATH,
    DeviceContract,
    RoundTrip,
    ServeObserved,
    check_codec_round_trips,
    check_device,
    check_device_fields,
    check_device_filter,
    check_device_registration,
    check_device_sim,
    check_wall_dead_transport,
    check_wall_lifecycle,
    check_wall_matches_sim,
    check_wall_safe_command_on_close,
    make_device,
)
from taskforge.testing.task import (
    TaskContract,
    check_task,
    check_task_check_env,
    check_task_composes,
    check_task_deterministic,
    check_task_random_steps,
)

__all__ = [
    "DEVICE_NAME",
    "DEVICE_PATH",
    "TIME_LIMIT",
    "DeviceContract",
    "RoundTrip",
    "ServeObserved",
    "TaskContract",
    "check_codec_round_trips",
    "check_device",
    "check_device_fields",
    "check_device_filter",
    "check_device_registration",
    "check_device_sim",
    "check_task",
    "check_task_check_env",
    "check_task_composes",
    "check_task_deterministic",
    "check_task_random_steps",
    "check_wall_dead_transport",
    "check_wall_lifecycle",
    "check_wall_matches_sim",
    "check_wall_safe_command_on_close",
    "make_device",
]
