"""The USB adapter's latency timer (``taskforge.devices.usb_serial``), with a fake sysfs tree."""

from __future__ import annotations

import os

import pytest

from taskforge.devices import usb_serial
from taskforge.devices.dxl.driver import DxlDriver
from taskforge.errors import DeviceError


@pytest.fixture
def sysfs(tmp_path):
    """A sysfs tree with ttyUSB0 at ``ms`` and a /dev/serial/by-id style symlink to it."""
    dev = tmp_path / "dev"
    dev.mkdir()
    (dev / "ttyUSB0").write_text("")
    by_id = tmp_path / "usb-FTDI_FT232R_USB_UART_A1-if00-port0"
    os.symlink(dev / "ttyUSB0", by_id)
    root = tmp_path / "sys"
    (root / "ttyUSB0").mkdir(parents=True)

    def at(ms: int):
        (root / "ttyUSB0" / "latency_timer").write_text(f"{ms}\n")
        return root, str(by_id)

    return at


def test_the_timer_is_read_through_a_symlink(sysfs):
    root, port = sysfs(16)
    assert usb_serial.latency_timer_ms(port, root) == 16


def test_an_unknown_adapter_is_not_checked(tmp_path):
    assert usb_serial.latency_timer_ms("/dev/pts/3", tmp_path) is None
    assert usb_serial.check_latency("/dev/pts/3", 0.005, tmp_path) is None


def test_the_ftdi_default_is_refused_naming_the_fix(sysfs):
    root, port = sysfs(16)
    with pytest.raises(DeviceError) as info:
        usb_serial.check_latency(port, 0.005, root)
    message = str(info.value)
    assert port in message and "latency timer is 16 ms" in message
    assert f"echo 1 | sudo tee {root}/ttyUSB0/latency_timer" in message
    assert 'ATTR{latency_timer}="1"' in message


@pytest.mark.parametrize(("ms", "ok"), [(1, True), (2, True), (3, False)])
def test_the_timer_must_fit_in_half_the_reply_timeout(sysfs, ms, ok):
    root, port = sysfs(ms)
    if ok:
        assert usb_serial.check_latency(port, 0.005, root) == ms
    else:
        with pytest.raises(DeviceError):
            usb_serial.check_latency(port, 0.005, root)


def test_the_dynamixel_driver_checks_before_opening_the_port(sysfs, monkeypatch):
    root, port = sysfs(16)
    monkeypatch.setattr(usb_serial, "SYSFS", root)
    opened = []
    monkeypatch.setattr("serial.Serial", lambda *a, **k: opened.append(a))
    driver = DxlDriver(port, dxl_id=1, timeout_s=0.005)
    with pytest.raises(DeviceError, match="latency timer is 16 ms"):
        driver.open()
    assert opened == [] and not driver.is_open
