"""Task registry: task name -> env class and scripted expert (one place to add a task)."""

from __future__ import annotations

import numpy as np

from fmvla.tasks.base import BimanualWrenchEnv
from fmvla.tasks.buttons import ButtonsEnv
from fmvla.tasks.buttons_expert import ButtonsExpert

TASKS: dict[str, tuple[type[BimanualWrenchEnv], type]] = {
    "buttons": (ButtonsEnv, ButtonsExpert),
}


def _lookup(task: str):
    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; available: {sorted(TASKS)}")
    return TASKS[task]


def make_env(task: str, **env_kwargs) -> BimanualWrenchEnv:
    return _lookup(task)[0](**env_kwargs)


def make_expert(task: str, env: BimanualWrenchEnv, rng: np.random.Generator, config: dict | None = None):
    """The task's scripted expert for the episode the env was just reset to."""
    return _lookup(task)[1](env, rng, config)
