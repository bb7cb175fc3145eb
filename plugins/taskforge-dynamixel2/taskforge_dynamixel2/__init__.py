"""taskforge-dynamixel2: Dynamixel Protocol 2.0 servos (MX-64(2.0), X-series) for taskforge.

Modules, as in taskforge's built-in ``taskforge/devices/dxl/``:

* :mod:`~taskforge_dynamixel2.protocol`: pure Protocol 2.0 codec (CRC-16, stuffing, stream reader);
* :mod:`~taskforge_dynamixel2.control_table`, :mod:`~taskforge_dynamixel2.units`: the table, units;
* :mod:`~taskforge_dynamixel2.driver`: the pyserial driver (current control);
* :mod:`~taskforge_dynamixel2.firmware`: the simulated firmware over taskforge's MX-64 model;
* :mod:`~taskforge_dynamixel2.server`: the pty protocol server (``taskforge sim dxl_x``);
* :mod:`~taskforge_dynamixel2.device`: the ``dxl_x`` device (params, safety filter, simulators);
* :mod:`~taskforge_dynamixel2.plugin`: the entry point that registers it.

Importing this package registers nothing and opens nothing.
"""

__version__ = "0.1.0"
