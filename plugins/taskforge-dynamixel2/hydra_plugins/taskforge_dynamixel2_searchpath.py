"""Adds this distribution's configs to Hydra's search path, so ``task=dxl_reacher_p2`` is found.

Hydra imports every module of the ``hydra_plugins`` namespace package when it starts (so this one
imports nothing but Hydra). ``hydra_plugins`` has no ``__init__.py``: it is shared by every
installed Hydra plugin.
"""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class TaskforgeDynamixel2SearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="taskforge-dynamixel2",
                           path="pkg://taskforge_dynamixel2.conf")
