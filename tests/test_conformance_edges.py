"""Does the conformance kit (taskforge.testing) fail a broken device? (found by an independent
review, with the example plugin's ``dxl_x``; skipped where the plugin is not installed)

Each test builds a deliberately broken variant of the plugin's ``dxl_x`` and expects the kit to
raise AssertionError. Broken device types are registered under test-only names and removed
again; servers are the kit's own (stopped by it).
"""

from __future__ import annotations

import contextlib
import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("taskforge_dynamixel2")

from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2.device import DxlX
from taskforge_dynamixel2.driver import DxlXDriver

from taskforge import testing
from taskforge.registry import REGISTRY

_PLUGIN_TESTS = (Path(__file__).resolve().parents[1] / "plugins" / "taskforge-dynamixel2"
                 / "tests")


def _plugin_contract():
    """The plugin's own tests/test_dxl2_conformance.py (its config and serve_observed hook)."""
    spec = importlib.util.spec_from_file_location(
        "_edges_dxl2_conformance", _PLUGIN_TESTS / "test_dxl2_conformance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def register():
    added = []

    def add(name, cls):
        REGISTRY.load_builtins()
        REGISTRY.add("device", name, cls)
        added.append(name)

    yield add
    for name in added:
        REGISTRY._parts["device"].pop(name, None)


# -- a driver that never commands the safe state ---------------------------------------------------
class NoSafeDriver(DxlXDriver):
    def send_safe(self) -> None:  # forgets Goal Current 0
        pass

    def close(self) -> None:  # drops the port: the servo keeps its last goal
        self._close_port()


class NoSafeDxlX(DxlX):
    def make_driver(self):
        driver = super().make_driver()
        driver.__class__ = NoSafeDriver
        return driver


def test_safe_command_on_close_fails_a_driver_that_never_sends_it(register):
    contract = _plugin_contract()
    register("dxl_x_review_nosafe", NoSafeDxlX)
    with pytest.raises(AssertionError, match="safe command"):
        testing.check_wall_safe_command_on_close(
            "dxl_x_review_nosafe", contract.DEVICE_CONFIG,
            contract.TestDxlXContract().serve_observed, timeout=5.0)


# -- a decoder that forgot its CRC --------------------------------------------------------------
def _decode_status_without_crc(frame: bytes) -> p2.StatusPacket:
    frame = bytes(frame)
    if len(frame) < p2.PREFIX + p2.MIN_STATUS_LEN or frame[:4] != p2.HEADER:
        raise p2.ProtocolError("not a frame", frame)
    body = p2.unstuff(frame[p2.PREFIX:-2])
    return p2.StatusPacket(frame[4], body[1], body[2:])


def test_codec_check_fails_a_decoder_that_ignores_the_crc():
    frame = p2.encode_status(1, 0, bytes(range(21)))
    trip = testing.RoundTrip(frame, _decode_status_without_crc,
                             lambda s: p2.encode_status(s.id, s.error, s.params))
    with pytest.raises(AssertionError):
        testing.check_codec_round_trips([trip], owner="dxl_x (no CRC check)")


# -- a driver that delivers the fields in the wrong order ---------------------------------------
class SwappedDriver(DxlXDriver):
    def exchange(self, command):
        fields = super().exchange(command)
        if fields is None:
            return None
        position, velocity, *rest = fields
        return (velocity, position, *rest)  # position and velocity swapped


class SwappedDxlX(DxlX):
    def make_driver(self):
        driver = super().make_driver()
        driver.__class__ = SwappedDriver
        return driver

    @contextlib.contextmanager
    def serve(self):  # DxlX.serve() yields a plain DxlX (device.py:229)
        with super().serve() as served:
            yield type(self)(served.params, name=served.name)


def test_the_wall_checks_fail_a_driver_whose_fields_are_out_of_order(register):
    """Its fields stay within their bounds; compared with the simulator's at rest they do not
    (check_wall_matches_sim, which the review's finding added)."""
    contract = _plugin_contract()
    register("dxl_x_review_swapped", SwappedDxlX)
    testing.check_wall_lifecycle("dxl_x_review_swapped", contract.DEVICE_CONFIG, cycles=5,
                                 timeout=5.0)  # the bounds alone let it pass
    with pytest.raises(AssertionError, match=r"field position_rad reads 0 rad .* -1\.308\d* in "
                                             r"the simulator"):
        testing.check_wall_matches_sim("dxl_x_review_swapped", contract.DEVICE_CONFIG,
                                       timeout=5.0)


def test_the_simulator_comparison_names_an_unknown_unmatched_field():
    contract = _plugin_contract()
    with pytest.raises(AssertionError, match="unmatched_fields names no packet field"):
        testing.check_wall_matches_sim("dxl_x", contract.DEVICE_CONFIG,
                                       unmatched_fields=("clock",))


# -- counters the runtime cannot carry ------------------------------------------------------------
class BadStatKeysDxlX(DxlX):
    stat_keys = ("ok", "watchdog_trips")  # "ok" is a standard counter already


def test_device_fields_check_fails_stat_keys_the_runtime_cannot_carry(register):
    contract = _plugin_contract()
    register("dxl_x_review_stat_keys", BadStatKeysDxlX)
    with pytest.raises(AssertionError, match="stat_keys: driver counter 'ok' is already"):
        testing.check_device_fields("dxl_x_review_stat_keys", contract.DEVICE_CONFIG)
