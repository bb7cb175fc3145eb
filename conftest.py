"""Root of the test run: taskforge's tests, and the example plugin's when it is installed
(``pip install ./plugins/taskforge-dynamixel2``; CI installs it, as a third party would)."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("taskforge_dynamixel2") else [
    "plugins/taskforge-dynamixel2/tests"]
