"""Locations inside the repository (configs) that code outside Hydra entries needs."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
CONF_DIR = REPO_ROOT / "conf"
