"""predzoo's built-in plugins, installed as ``predzoo_plugins`` and registered through entry points in
predzoo's own ``pyproject.toml`` exactly as a third-party package's would be."""
