"""taskforge's conformance kit (``taskforge.testing``) applied to the plugin's device and task.

Skipped as a whole on a taskforge without the kit.
"""

from __future__ import annotations

import contextlib
import dataclasses

import pytest

testing = pytest.importorskip("taskforge.testing")

from taskforge_dynamixel2 import protocol as p2  # noqa: E402

DEVICE_CONFIG = {  # devices.dxl of dxl_reacher_p2.yaml, without 'type'
    "transport": "sim", "id": 1, "model": 311, "baud": 1_000_000, "rw_cycle": 0.010,
    "command_timeout": 1.0, "bus_watchdog_ms": 100,
    "limits": {"current_ma": 100, "angle_deg": [-150, 0], "temperature_c": 60,
               "push_back_ma": 50},
    "sim": {"position_deg": -75},
}


class TestDxlXContract(testing.DeviceContract):
    device_type = "dxl_x"
    config = DEVICE_CONFIG

    def codec_round_trips(self):
        frames = [p2.encode_status(1, 0, bytes(21)), p2.encode_status(7, 0x80, b"\xff\xff\xfd"),
                  p2.encode_status(1, p2.ERR_ACCESS)]
        for frame in frames:
            yield testing.RoundTrip(frame, p2.decode_status,
                                    lambda s: p2.encode_status(s.id, s.error, s.params),
                                    label=frame.hex(" "))
        for frame in (p2.encode_read(1, 126, 21), p2.encode_write(1, 102, b"\x0f\x00"),
                      p2.encode_sync_read(132, 4, [1, 2])):
            yield testing.RoundTrip(
                frame, p2.decode_instruction,
                lambda s: p2.encode_instruction(s.id, s.instruction, s.params),
                label=frame.hex(" "))

    @contextlib.contextmanager
    def serve_observed(self, device):
        from taskforge_dynamixel2.server import DxlXServer

        with DxlXServer(position_rad=-1.309) as server:
            # The bus watchdog off: its own zeroing of the goal would pass for the safe command
            # the kit checks the driver sends; only what the host writes is observed.
            params = dataclasses.replace(device.params, transport=f"serial://{server.path}",
                                         bus_watchdog_ms=0)
            yield type(device)(params, name=device.name), lambda: [
                (ma,) for _, ma in list(server.commands)]


class TestReacherP2Contract(testing.TaskContract):
    task = "dxl_reacher_p2"
