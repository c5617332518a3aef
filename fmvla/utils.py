"""Small helpers shared across fmvla."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path


def optional_seconds(value, name: str) -> float | None:
    """A setting that is null (off) or a duration in seconds > 0, as a float; refused otherwise, by `name`."""
    if value is None:
        return None
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = float("nan")
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{name}={value!r}: expected null (off) or a duration in seconds > 0")
    return seconds


def dataclass_from_dict(cls, cfg, where: str):
    """Build dataclass `cls` from a config mapping, naming the config section and the keys in any error
    (unknown keys, missing required fields, not a mapping). Lists from YAML become tuples (dataclass
    defaults use tuples for ranges)."""
    if cfg is not None and not isinstance(cfg, Mapping):
        raise ValueError(f"{where} must be a mapping of {cls.__name__} fields, got {type(cfg).__name__}")
    cfg = dict(cfg or {})
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(cfg) - fields
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} (unknown {cls.__name__} fields); "
                         f"valid: {sorted(fields)}")
    missing = sorted(f.name for f in dataclasses.fields(cls) if f.name not in cfg
                     and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
    if missing:
        raise ValueError(f"{where}: missing {cls.__name__} fields {missing}")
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


def exit_on_interrupt(code: int = 130) -> None:
    """In a pool worker: Ctrl-C (SIGINT reaches the whole process group) ends this worker at once and
    quietly; the parent reports the interruption and keeps what was finished. A file the worker was
    writing is still a temp file (atomic_path), never a finished one. Without this, a worker idle in its
    queue when Ctrl-C comes prints a KeyboardInterrupt traceback."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # a background job (nohup, `&`): the parent ignores it too
        return
    signal.signal(signal.SIGINT, lambda signum, frame: os._exit(code))


def temp_path_for(path: Path) -> Path:
    """The hidden temporary name `atomic_path` writes first, beside `path`: `.<stem>.tmp-<pid><suffix>`
    (a dot name, which folder scans that want finished files skip: pathlib's glob does match it; the pid
    keeps parallel writers apart and names a stale one's writer;
    the suffix stays, since writers such as imageio and matplotlib pick the format from it)."""
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Write a file all or nothing: yields a temporary path beside `path`; when the block ends the file is
    flushed to disk and renamed over `path`, so readers see the old file or the whole new one, and a crash
    or kill at any point leaves the old one. On an error the temporary file is removed."""
    path = Path(path)
    tmp = temp_path_for(path)
    try:
        yield tmp
        with open(tmp, "rb") as fh:  # on disk before the rename: a power cut cannot leave an empty file
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | Path, obj, **dumps_kwargs) -> None:
    write_text_atomic(path, json.dumps(obj, **dumps_kwargs))
