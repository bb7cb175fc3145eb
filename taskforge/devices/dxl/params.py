"""Parameters of the simulated MX-64, in a module of their own: a plugin may build on them
(``taskforge_dynamixel2`` does) without importing :mod:`taskforge.devices.dxl.device`, whose
import registers the ``dxl_mx64`` device type."""

from __future__ import annotations

from dataclasses import dataclass

from taskforge.params import param

__all__ = ["DxlSimParams"]


@dataclass(frozen=True)
class DxlSimParams:
    position_deg: float = param(0.0, ge=-180.0, le=180.0, unit="deg")
    """Initial horn position of the simulator."""
    ambient_c: float = param(25.0, ge=-20.0, le=60.0, unit="C")
    """Ambient (and initial) temperature of the simulator."""
    corrupt_rate: float = param(0.0, ge=0.0, le=1.0)
    """Protocol server only: probability per reply byte of a flipped bit."""
    drop_rate: float = param(0.0, ge=0.0, le=1.0)
    """Protocol server only: probability per reply byte of dropping it."""
    faults: tuple[str, ...] = param(())
    """Protocol server only (``clock=wall`` with ``transport: sim``): faults to inject, in the
    ``--fault`` grammar of :mod:`taskforge.devices.faults`, e.g. ``[corrupt=0.01@2, silent@5]``."""
