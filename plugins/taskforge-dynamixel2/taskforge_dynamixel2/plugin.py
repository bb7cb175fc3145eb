"""The ``taskforge.plugins`` entry point of this distribution.

``dxl_x = "taskforge_dynamixel2.plugin:register"``: taskforge calls :func:`register` with its
registry the first time a task (or ``taskforge plugins``) asks for ``dxl_x``. Registering here,
rather than with ``@register`` at import of :mod:`taskforge_dynamixel2.device`, means that
importing the device module (tests, a spawned device-loop process unpickling the device) never
registers it under the wrong origin: the registry records the distribution that the entry point
belongs to.
"""

from __future__ import annotations


def register(registry) -> None:
    from taskforge_dynamixel2.device import DxlX

    registry.add("device", "dxl_x", DxlX)
