"""Small helpers shared across fmvla."""

from __future__ import annotations

import dataclasses


def dataclass_from_dict(cls, cfg: dict | None, where: str):
    """Build dataclass `cls` from a config mapping, naming the config section in any error.

    Lists from YAML become tuples (dataclass defaults use tuples for ranges)."""
    cfg = dict(cfg or {})
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(cfg) - fields
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; valid: {sorted(fields)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})


def exit_with_parent(poll_s: float = 0.5) -> None:
    """Make this worker process exit as soon as the process that started it dies (e.g. `kill -9` of
    the parent): a daemon thread watches the parent pid. Without it a pool worker keeps running, writes
    more files and then blocks for good on a pipe nobody reads."""
    import multiprocessing
    import os
    import threading
    import time

    spawner = multiprocessing.parent_process()  # the pool's process, known even if it already died
    parent = spawner.pid if spawner is not None else os.getppid()
    if os.getppid() != parent:
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
