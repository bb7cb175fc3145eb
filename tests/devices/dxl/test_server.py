"""The MX-64 protocol server: pure ControlTable.handle, DxlServer over its pty, the CLI."""

from __future__ import annotations

import signal
import statistics
import time

import pytest
import serial

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.firmware import MAX_STEP_S, ControlTable, InstructionFramer
from taskforge.devices.dxl.model import MX64Model
from taskforge.devices.dxl.server import DxlServer, main, serve_subprocess
from taskforge.errors import DeviceError, ProtocolError

STATUS = 6  # bytes of a status packet without parameters


def inst(instruction: int, params: bytes = b"", dxl_id: int = 1) -> p1.InstructionPacket:
    return p1.InstructionPacket(dxl_id, instruction, bytes(params))


def write_field(table: ControlTable, name: str, value: int, now: float = 0.0) -> p1.StatusPacket:
    entry = ct.TABLE[name]
    packet = inst(p1.WRITE, bytes((entry.address,)) + ct.encode_field(name, value))
    return p1.decode_status(table.handle(packet, now))


def read_block(table: ControlTable, now: float) -> p1.StatusPacket:
    return p1.decode_status(table.handle(inst(p1.READ, bytes((0, ct.BLOCK_LENGTH))), now))


def ping(table: ControlTable, now: float = 0.0) -> p1.StatusPacket:
    return p1.decode_status(table.handle(inst(p1.PING), now))


# -- ControlTable.handle (pure) ---------------------------------------------------------------
def test_read_full_block_has_factory_table_and_model_state():
    table = ControlTable(MX64Model(position_rad=1.0), dxl_id=7)
    reply = table.handle(inst(p1.READ, bytes((0, 74)), dxl_id=7), 0.0)
    status = p1.decode_status(reply)
    assert (status.id, status.error, len(status.params)) == (7, 0, 74)
    block = status.params
    assert ct.read_field(block, "model_number") == 310
    assert ct.read_field(block, "id") == 7
    assert ct.read_field(block, "return_delay_time") == 250
    assert ct.read_field(block, "temperature_limit") == 80
    assert ct.read_field(block, "present_position") == units.rad_to_ticks(1.0)
    assert ct.read_field(block, "present_voltage") == round(table.model.voltage_v * 10)
    assert ct.read_field(block, "current") == units.ma_to_current(table.model.current_ma)


def test_read_past_the_table_reads_zeros_and_bad_length_is_a_range_error():
    table = ControlTable()
    status = p1.decode_status(table.handle(inst(p1.READ, bytes((70, 10))), 0.0))
    assert len(status.params) == 10 and status.params[4:] == bytes(6)
    assert p1.decode_status(table.handle(inst(p1.READ, bytes((0, 0))), 0.0)).error == p1.ERR_RANGE
    assert ping(table).error == 0


@pytest.mark.parametrize("sign", [1, -1], ids=["ccw", "cw"])
def test_write_goal_torque_moves_the_model(sign):
    seen = []
    table = ControlTable(on_goal_torque=lambda t, ma: seen.append((t, ma)))
    assert write_field(table, "torque_control_mode_enable", 1).error == 0
    assert table.field("torque_enable") == 1 and table.model.torque_enabled
    goal = units.ma_to_goal_torque(sign * 1350.0)
    assert write_field(table, "goal_torque", goal, now=0.0).error == 0
    assert seen == [(0.0, sign * 1350.0)]
    assert table.goal_current_ma() == sign * 1350.0
    block = read_block(table, 0.2).params
    assert sign * units.speed_to_rad_s(ct.read_field(block, "present_speed")) > 0
    assert sign * (ct.read_field(block, "present_position") - units.rad_to_ticks(0.0)) > 0
    assert sign * units.current_to_ma(ct.read_field(block, "current")) > 0
    assert ct.read_field(block, "moving") == 1


def test_no_current_outside_torque_control_mode():
    table = ControlTable()
    write_field(table, "torque_enable", 1)
    write_field(table, "goal_torque", 300)
    assert table.goal_current_ma() == 0.0
    block = read_block(table, 0.2).params
    assert ct.read_field(block, "present_position") == units.rad_to_ticks(0.0)


class RecordingModel:
    """Duck-typed model that records the steps it is given."""

    position_rad = velocity_rad_s = current_ma = load = 0.0
    temperature_c, voltage_v, torque_enabled = 25.0, 12.0, False

    def __init__(self):
        self.steps: list[float] = []

    def step(self, goal_current_ma: float, dt: float) -> None:
        self.steps.append(dt)


def test_model_is_advanced_in_steps_of_at_most_5_ms():
    model = RecordingModel()
    table = ControlTable(model)
    ping(table, 10.0)  # first packet only sets the clock
    assert model.steps == []
    ping(table, 10.123)
    assert len(model.steps) == 25 and max(model.steps) <= MAX_STEP_S
    assert sum(model.steps) == pytest.approx(0.123)
    ping(table, 10.0)  # time never runs backwards
    assert len(model.steps) == 25


def _limit_then(table: ControlTable, name: str, value: int) -> None:
    assert write_field(table, name, value).error == 0


@pytest.mark.parametrize(
    ("setup", "address", "data"),
    [
        ((), 71, (2048).to_bytes(2, "little")),
        ((("torque_limit", 500),), 71, (501).to_bytes(2, "little")),
        ((("max_torque", 300),), 71, (1024 + 301).to_bytes(2, "little")),
        ((), 36, (100).to_bytes(2, "little")),
        ((), 0, (311).to_bytes(2, "little")),
        ((), 43, b"\x10"),
        ((), 10, b"\x00"),
        ((), 73, b"\x00\x00"),
        ((), 16, b"\x03"),
        ((), 24, b"\x02"),
        ((("lock", 1),), 5, b"\x00"),
    ],
    ids=[
        "goal-torque-2048", "above-torque-limit", "above-max-torque", "present-position",
        "model-number", "temperature", "reserved", "past-table", "status-level-3",
        "torque-enable-2", "eeprom-locked",
    ],
)  # fmt: skip
def test_bad_writes_set_range_error_and_change_nothing(setup, address, data):
    table = ControlTable()
    for name, value in setup:
        _limit_then(table, name, value)
    before = bytes(table.read(0, 74))
    status = p1.decode_status(table.handle(inst(p1.WRITE, bytes((address,)) + data), 0.0))
    assert status.error == p1.ERR_RANGE
    assert table.read(0, 74) == before


def test_goal_torque_within_limits_is_accepted_in_both_directions():
    table = ControlTable()
    _limit_then(table, "torque_limit", 500)
    assert write_field(table, "goal_torque", 500).error == 0
    assert write_field(table, "goal_torque", 1024 + 500).error == 0
    assert table.field("goal_torque") == 1524


def test_overheating_sets_the_bit_and_shutdown_latches_torque_off():
    table = ControlTable(MX64Model(temperature_c=30.0))
    write_field(table, "torque_control_mode_enable", 1)
    assert table.model.torque_enabled
    status = write_field(table, "temperature_limit", 20)  # now 30 C > 20 C
    assert status.error & p1.ERR_OVERHEATING
    assert not table.model.torque_enabled and table.shutdown_latched
    assert table.field("torque_enable") == 0
    for status in (ping(table), read_block(table, 0.01), write_field(table, "torque_enable", 1)):
        assert status.error & p1.ERR_OVERHEATING
    assert not table.model.torque_enabled  # re-enabling while hot does nothing
    assert write_field(table, "temperature_limit", 80).error == 0  # cooled below the limit
    assert ping(table).error == 0
    assert not table.model.torque_enabled  # still latched until torque is written again
    assert write_field(table, "torque_control_mode_enable", 1).error == 0
    assert table.model.torque_enabled and not table.shutdown_latched


def test_overheating_without_the_shutdown_bit_keeps_torque():
    table = ControlTable(MX64Model(temperature_c=30.0))
    write_field(table, "shutdown", p1.ERR_OVERLOAD)
    write_field(table, "torque_control_mode_enable", 1)
    assert write_field(table, "temperature_limit", 20).error == p1.ERR_OVERHEATING
    assert table.model.torque_enabled


def test_forced_overheat_flags_every_status_and_shuts_down():
    table = ControlTable(force_overheat=True)
    assert ping(table).error == p1.ERR_OVERHEATING
    assert write_field(table, "torque_control_mode_enable", 1).error == p1.ERR_OVERHEATING
    assert not table.model.torque_enabled


def test_bad_checksum_is_answered_with_checksum_error_and_not_executed():
    table = ControlTable()
    frame = bytearray(p1.encode_write(1, 71, (200).to_bytes(2, "little")))
    frame[-1] ^= 0x5A
    status = p1.decode_status(table.handle_frame(bytes(frame), 0.0))
    assert (status.id, status.error, status.params) == (1, p1.ERR_CHECKSUM, b"")
    assert table.field("goal_torque") == 0
    other = bytearray(p1.encode_ping(2))
    other[-1] ^= 1
    assert table.handle_frame(bytes(other), 0.0) is None
    broadcast = bytearray(p1.encode_write(p1.BROADCAST_ID, 25, b"\x01"))
    broadcast[-1] ^= 1
    assert table.handle_frame(bytes(broadcast), 0.0) is None
    assert table.handle_frame(p1.encode_ping(1), 0.0) == p1.encode_status(1, 0)


@pytest.mark.parametrize(
    "packet",
    [inst(0x55), inst(p1.ACTION), inst(p1.READ, b"\x00"), inst(p1.WRITE, b"\x18")],
    ids=["unknown", "action-without-reg-write", "read-1-param", "write-no-data"],
)
def test_unknown_or_malformed_instruction_is_an_instruction_error(packet):
    table = ControlTable()
    status = p1.decode_status(table.handle(packet, 0.0))
    assert status.error == p1.ERR_INSTRUCTION and status.params == b""


def test_status_return_level_other_ids_and_broadcast():
    table = ControlTable()
    assert table.handle(inst(p1.PING, dxl_id=2), 0.0) is None
    assert table.handle(inst(p1.WRITE, b"\x19\x01", dxl_id=p1.BROADCAST_ID), 0.0) is None
    assert table.field("led") == 1  # executed, not answered
    assert table.handle(inst(p1.WRITE, b"\x10\x01"), 0.0) is None  # level 1 from this write on
    assert table.handle(inst(p1.WRITE, b"\x19\x00"), 0.0) is None
    assert table.field("led") == 0
    assert len(p1.decode_status(table.handle(inst(p1.READ, b"\x00\x02"), 0.0)).params) == 2
    table.handle(inst(p1.WRITE, b"\x10\x00"), 0.0)
    assert table.handle(inst(p1.READ, b"\x00\x02"), 0.0) is None
    assert ping(table).error == 0


def test_reg_write_action_and_reset():
    table = ControlTable(dxl_id=5)
    status = table.handle(inst(p1.REG_WRITE, b"\x19\x01", dxl_id=5), 0.0)
    assert p1.decode_status(status).error == 0
    assert table.field("led") == 0 and table.read(44, 1) == b"\x01"
    assert table.handle(inst(p1.ACTION, dxl_id=p1.BROADCAST_ID), 0.0) is None
    assert table.field("led") == 1 and table.read(44, 1) == b"\x00"
    assert p1.decode_status(table.handle(inst(p1.RESET, dxl_id=5), 0.0)).id == 5
    assert table.dxl_id == 1 and table.field("led") == 0


def test_sync_write_and_bulk_read_reference_examples():
    table = ControlTable()
    sync = bytes.fromhex("FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67")
    assert table.handle_frame(sync, 0.0) is None
    assert (table.field("goal_position"), table.field("moving_speed")) == (0x220, 0x360)
    bulk = bytes.fromhex("FF FF FE 09 92 00 02 01 1E 02 02 24 1D")
    status = p1.decode_status(table.handle_frame(bulk, 0.0))
    assert (status.id, status.params) == (1, (0x220).to_bytes(2, "little"))
    assert table.handle(p1.decode_instruction(p1.encode_bulk_read([(2, 3, 36)])), 0.0) is None


def test_framer_resyncs_splits_and_expires_stale_partials():
    framer = InstructionFramer()
    ping1, read1 = p1.encode_ping(1), p1.encode_read(1, 0, 74)
    assert framer.feed(b"\x00\x12\xff" + ping1 + read1[:3]) == [ping1]
    assert framer.feed(read1[3:]) == [read1]
    assert framer.feed(b"\xff\xff\x01\xf0\x02") == [] and framer.pending == 5
    assert framer.expire() == [] and framer.pending == 0
    assert framer.feed(b"\xff\xff\x01\x09" + ping1) == []  # bogus LEN swallows the ping...
    assert framer.expire() == [ping1]  # ...until the line goes quiet


# -- DxlServer over its pty -------------------------------------------------------------------
@pytest.fixture
def serve():
    servers: list[DxlServer] = []
    ports: list[serial.Serial] = []

    def _serve(timeout: float = 1.0, **kwargs) -> tuple[DxlServer, serial.Serial]:
        server = DxlServer(**kwargs)
        servers.append(server)
        port = serial.Serial(server.start(), timeout=timeout)
        ports.append(port)
        return server, port

    yield _serve
    for port in ports:
        port.close()
    for server in servers:
        server.stop()


def transact(port: serial.Serial, frame: bytes, n_params: int = 0) -> bytes:
    port.write(frame)
    return port.read(STATUS + n_params)


def test_ping_read_write_round_trips(serve):
    server, port = serve(dxl_id=3)
    assert transact(port, p1.encode_ping(3)) == p1.encode_status(3, 0)
    status = p1.decode_status(transact(port, p1.encode_read(3, 0, 74), 74))
    assert ct.read_field(status.params, "model_number") == 310
    assert ct.read_field(status.params, "id") == 3
    assert transact(port, p1.encode_write(3, 70, b"\x01")) == p1.encode_status(3, 0)
    goal = units.ma_to_goal_torque(1350.0).to_bytes(2, "little")
    assert transact(port, p1.encode_write(3, 71, goal)) == p1.encode_status(3, 0)
    time.sleep(0.2)  # the model runs in real time between requests
    block = p1.decode_status(transact(port, p1.encode_read(3, 0, 74), 74)).params
    assert units.speed_to_rad_s(ct.read_field(block, "present_speed")) > 0
    assert ct.read_field(block, "present_position") > units.rad_to_ticks(0.0)
    assert [ma for _, ma in server.commands] == [1350.0]
    assert (server.requests, server.replies, server.bad_checksums) == (5, 5, 0)


def test_noise_and_bad_checksum_over_the_wire(serve):
    server, port = serve()
    assert transact(port, b"\x00\xff\x13" + p1.encode_ping(1)) == p1.encode_status(1, 0)
    bad = bytearray(p1.encode_read(1, 0, 74))
    bad[-1] ^= 0xFF
    assert p1.decode_status(transact(port, bytes(bad))).error == p1.ERR_CHECKSUM
    assert (server.requests, server.bad_checksums) == (1, 1)


def test_corrupt_rate_one_gives_replies_that_fail_the_checksum(serve):
    server, port = serve(corrupt_rate=1.0, seed=3)
    expected = p1.encode_status(1, 0)
    reader = p1.PacketReader("status")
    for _ in range(5):
        reply = transact(port, p1.encode_ping(1))
        assert len(reply) == len(expected)
        assert all(a != b for a, b in zip(reply, expected, strict=True))
        with pytest.raises(ProtocolError):
            p1.decode_status(reply)
        assert reader.feed(reply) == []
    assert server.corrupted_bytes == 5 * len(expected) and server.replies == 5


def test_drop_rate_one_gives_no_bytes(serve):
    server, port = serve(drop_rate=1.0, timeout=0.2)
    assert transact(port, p1.encode_ping(1)) == b""
    assert server.dropped_bytes == STATUS and server.replies == 1


def test_no_reply_after_stops_replies(serve):
    server, port = serve(no_reply_after=0.3, timeout=0.2)
    assert transact(port, p1.encode_ping(1)) == p1.encode_status(1, 0)
    time.sleep(0.35)
    assert transact(port, p1.encode_ping(1)) == b""
    assert transact(port, p1.encode_write(1, 25, b"\x01")) == b""
    assert (server.requests, server.replies) == (3, 1)
    assert server.table.field("led") == 1  # its TX line is dead: it still executes commands


def test_command_log_gets_one_flushed_line_per_goal_torque_write(serve, tmp_path):
    log = tmp_path / "commands.csv"
    server, port = serve(log_path=log)
    transact(port, p1.encode_write(1, 70, b"\x01"))
    for ma in (-450.0, 0.0, 900.0):
        value = units.ma_to_goal_torque(ma).to_bytes(2, "little")
        assert transact(port, p1.encode_write(1, 71, value)) == p1.encode_status(1, 0)
    transact(port, p1.encode_write(1, 71, (2048).to_bytes(2, "little")), 0)  # rejected: no line
    lines = log.read_text().splitlines()  # read while the server still runs: flushed
    assert [float(line.split(",")[1]) for line in lines] == [-450.0, 0.0, 900.0]
    times = [float(line.split(",")[0]) for line in lines]
    assert times == sorted(times) and abs(times[-1] - time.monotonic()) < 5.0
    assert [round(t, 6) for t, _ in server.commands] == times


def test_idle_server_sleeps_and_stops_promptly(serve):
    server, port = serve()
    transact(port, p1.encode_ping(1))
    cpu0, t0 = time.process_time(), time.monotonic()
    time.sleep(0.5)
    assert time.process_time() - cpu0 < 0.1 * (time.monotonic() - t0) + 0.02
    thread = server._thread
    t0 = time.monotonic()
    server.stop()
    assert not thread.is_alive() and time.monotonic() - t0 < 0.5
    server.stop()  # idempotent


def test_block_read_latency_over_the_pty(serve):
    _, port = serve()
    transact(port, p1.encode_write(1, 5, b"\x00"))  # return delay 0, as the study set it
    frame, samples = p1.encode_read(1, 0, 74), []
    for _ in range(50):
        t0 = time.perf_counter()
        assert len(transact(port, frame, 74)) == 80
        samples.append(time.perf_counter() - t0)
    assert statistics.median(samples) < 0.02


# -- CLI and subprocess -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv",
    [["--bogus"], ["--drop-rate", "1.5"], ["--id", "300"], ["--id", "x"], ["--duration", "-1"]],
    ids=["unknown-flag", "rate", "id-range", "id-type", "duration"],
)
def test_main_bad_arguments_exit_2_with_one_line(argv, capsys):
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith("taskforge sim dxl: error:")


def test_main_prints_path_and_stops_after_duration(capsys):
    assert main(["--duration", "0.1", "--id", "4"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("/dev/")


def test_serve_subprocess_serves_logs_and_stops(tmp_path):
    log = tmp_path / "commands.csv"
    with serve_subprocess(["--id", "2", "--log", str(log)]) as (path, proc):
        with serial.Serial(path, timeout=2.0) as port:
            assert transact(port, p1.encode_ping(2)) == p1.encode_status(2, 0)
            assert transact(port, p1.encode_write(2, 71, b"\x10\x00")) == p1.encode_status(2, 0)
        assert log.read_text().strip().endswith(",72.0")
        assert proc.poll() is None
    assert proc.returncode == 0  # SIGTERM is a clean stop


def test_serve_subprocess_sigint_is_a_clean_stop():
    with serve_subprocess(["--overheat"]) as (path, proc):
        with serial.Serial(path, timeout=2.0) as port:
            assert p1.decode_status(transact(port, p1.encode_ping(1))).error & p1.ERR_OVERHEATING
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5.0) == 0


def test_serve_subprocess_reports_a_child_that_fails():
    with pytest.raises(DeviceError, match=r"exit code 2.*--drop-rate"):  # noqa: SIM117
        with serve_subprocess(["--drop-rate", "5"], timeout=5.0):
            pass
