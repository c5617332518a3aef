"""Task registry: task name -> env class and scripted expert (the one place to add a task).

Entries are "module:Class" strings imported on first use, so listing tasks costs no imports and a
task's module is only loaded when it is used.
"""

from __future__ import annotations

import importlib

import numpy as np

TASKS: dict[str, tuple[str, str]] = {
    "buttons": ("fmvla.tasks.buttons:ButtonsEnv", "fmvla.tasks.buttons_expert:ButtonsExpert"),
    "wipe": ("fmvla.tasks.wipe:WipeEnv", "fmvla.tasks.wipe_expert:WipeExpert"),
    "cups": ("fmvla.tasks.cups:CupsEnv", "fmvla.tasks.cups_expert:CupsExpert"),
}

# The event whose running count is the task's memory: what a policy must remember to act right.
MEMORY_EVENT: dict[str, str] = {"buttons": "click", "wipe": "round", "cups": "lift"}
# Tasks whose trial target N is how many memory events to make (presses, rounds); cups' target says which
# cup hides the block (0 front, 1 back).
TARGET_IS_EVENT_COUNT = frozenset({"buttons", "wipe"})


def _load(ref: str):
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


def _lookup(task: str) -> tuple[str, str]:
    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; available: {sorted(TASKS)}")
    return TASKS[task]


def env_class(task: str):
    return _load(_lookup(task)[0])


def make_env(task: str, **env_kwargs):
    return env_class(task)(**env_kwargs)


# keys of a task's `expert` config section that configure how its demos are executed, not the expert
ROLLOUT_KEYS = ("action_noise",)


def make_expert(task: str, env, rng: np.random.Generator, config: dict | None = None):
    """The task's scripted expert for the episode the env was just reset to (`ROLLOUT_KEYS` ignored)."""
    config = {k: v for k, v in (config or {}).items() if k not in ROLLOUT_KEYS}
    return _load(_lookup(task)[1])(env, rng, config)
