"""Hydra configs shipped by taskforge-dynamixel2 (task/), found through
``hydra_plugins/taskforge_dynamixel2_searchpath.py``."""
