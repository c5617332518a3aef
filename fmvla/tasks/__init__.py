"""Bimanual robosuite/MuJoCo tasks that record wrist wrench streams, with scripted experts."""

from __future__ import annotations

import logging

from fmvla.tasks import rendering as _rendering  # noqa: F401  (sets MUJOCO_GL before robosuite loads)

# robosuite logs import-time advice, a warning per unused controller part and an info line per env:
# noise for our users. A logger filter (unlike a level) survives robosuite resetting the level on import.
logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)
