"""Stages and tools around dist_core: files, configs and people live here."""
from pathlib import Path

# Absolute: Hydra resolves a relative config_path as a Python package from console scripts.
CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
