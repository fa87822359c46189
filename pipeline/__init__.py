"""Stages and tools around dist_core: files, configs and people live here."""
from pathlib import Path

# The repository (or installed source tree): configs/ and models/ live at its top, and
# relative mesh folders in prior configs are read from here, not from the current directory.
REPO_ROOT = Path(__file__).resolve().parent.parent
# Absolute: Hydra resolves a relative config_path as a Python package from console scripts.
CONFIG_DIR = REPO_ROOT / "configs"
