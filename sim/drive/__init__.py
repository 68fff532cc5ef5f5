"""See the package modules; `python -m` runs the node."""
