"""The USB serial adapter behind a port: its latency timer (Linux, FTDI), checked before use.

An FTDI adapter (the U2D2 and USB2Dynamixel for Dynamixels, the Create 2's cable) holds what it
received for up to its *latency timer* before passing it to the host: 16 ms by default. A
Dynamixel reply then takes up to 16 ms to reach the driver, longer than its reply timeout
(5 ms by default) and than a 10 ms read-write cycle, so every read would time out. Linux shows
the timer in sysfs; :func:`check_latency` reads it before the port is opened and refuses one
too slow for the driver's timeout, naming the fix. Where there is no such file (another
adapter, another OS, a virtual port) nothing is checked.
"""

from __future__ import annotations

import os
from pathlib import Path

from taskforge.errors import DeviceError

SYSFS = Path("/sys/bus/usb-serial/devices")
UDEV_RULE = ('ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", '
             'ATTR{latency_timer}="1"')


def latency_timer_ms(port: str, root: Path | None = None) -> int | None:
    """The latency timer of the FTDI adapter of ``port`` (a device path or a symlink to one,
    e.g. ``/dev/serial/by-id/...``) in ms, or None where it is not known (``root``: the sysfs
    directory, :data:`SYSFS`)."""
    root = SYSFS if root is None else root
    name = os.path.basename(os.path.realpath(port))
    try:
        return int((root / name / "latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def check_latency(port: str, timeout_s: float, root: Path | None = None) -> int | None:
    """Raise :class:`DeviceError` (before the port is opened) if the adapter's latency timer is
    longer than half of the reply timeout ``timeout_s``, so that a reply could miss it; return
    the timer in ms (None if unknown)."""
    root = SYSFS if root is None else root
    ms = latency_timer_ms(port, root)
    if ms is not None and ms / 1000.0 > timeout_s / 2:
        path = root / os.path.basename(os.path.realpath(port)) / "latency_timer"
        fix = (f"set it to 1 ms with `echo 1 | sudo tee {path}`, and for good with the udev "
               f"rule {UDEV_RULE}") if ms > 1 else "raise the reply timeout to 2 ms or more"
        raise DeviceError(port, f"the USB adapter's latency timer is {ms} ms, too slow for the "
                          f"reply timeout of {timeout_s * 1000:g} ms (replies would arrive up "
                          f"to {ms} ms late): {fix}")
    return ms


class AdapterChecked:
    """For a serial :class:`~taskforge.devices.base.Driver` (with ``port`` and ``timeout_s``):
    :meth:`check_adapter` at the start of ``open`` refuses a slow adapter (:func:`check_latency`),
    except in :meth:`rescue`, where a slow adapter only delays the replies and the safe WRITE
    must still go out."""

    _check_adapter = True

    def check_adapter(self) -> None:
        if self._check_adapter:
            check_latency(self.port, self.timeout_s)

    def rescue(self) -> None:
        self._check_adapter = False
        try:
            super().rescue()
        finally:
            del self._check_adapter
