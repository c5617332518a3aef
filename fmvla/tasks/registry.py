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


# env settings that the evaluation sets itself (what is rendered, how long an episode may run) or that pick
# which targets a reset draws (the evaluation names each trial's target): a dataset may differ in them
EVALUATION_OWN_ENV_KEYS = frozenset({"render", "cameras", "camera_height", "camera_width", "horizon_s", "targets"})


def env_setting_differences(task: str, recorded: dict, configured: dict, *, images: bool = False) -> dict[str, tuple]:
    """{key: (recorded, configured)} for the task's env settings on which a dataset (`recorded`) and a run's
    task config (`configured`) disagree; a key one side lacks counts as the env class's default, and a
    mapping on both sides is compared key by key (dotted keys, as Hydra overrides name them). `images`: the
    policy sees rendered frames, so how the geoms are painted (`render_geoms`) counts too."""
    import inspect
    import json

    defaults = {}
    for cls in env_class(task).__mro__:  # subclass defaults first: they override the base env's
        if "__init__" in vars(cls):
            for name, param in inspect.signature(cls.__init__).parameters.items():
                if param.default is not inspect.Parameter.empty:
                    defaults.setdefault(name, param.default)

    def plain(value):  # tuples from defaults and lists from JSON / YAML compare equal
        return json.loads(json.dumps(value))

    def compare(a, b, key, out):
        if isinstance(a, dict) and isinstance(b, dict):
            for sub in sorted(set(a) | set(b)):
                compare(a.get(sub), b.get(sub), f"{key}.{sub}", out)
        elif a != b:
            out[key] = (a, b)

    skip = EVALUATION_OWN_ENV_KEYS | (set() if images else {"render_geoms"})
    differences = {}
    for key in sorted((set(recorded) | set(configured)) - skip):
        compare(*(plain(side[key] if key in side else defaults.get(key)) for side in (recorded, configured)),
                key, differences)
    return differences


# keys of a task's `expert` config section that configure how its demos are executed, not the expert
ROLLOUT_KEYS = ("action_noise",)


def make_expert(task: str, env, rng: np.random.Generator, config: dict | None = None):
    """The task's scripted expert for the episode the env was just reset to (`ROLLOUT_KEYS` ignored)."""
    config = {k: v for k, v in (config or {}).items() if k not in ROLLOUT_KEYS}
    return _load(_lookup(task)[1])(env, rng, config)
