"""Gait files of the walking controller (m03_ctrl/walking.py): walk.toml."""
