"""targets parts of taskforge (registered on import of their modules)."""
