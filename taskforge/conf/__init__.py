"""Hydra configuration module of taskforge (task/, agent/ groups)."""
