"""taskforge: configuration-driven real-time reinforcement-learning tasks for physical robots.

Importing this package has no side effects: no port is opened, no plugin is loaded and no
process is started. Parts register when their package is imported by the registry.
"""

__version__ = "0.1.0"
