"""On-disk episode store: robomimic-style HDF5 datasets, resumable per-episode parts, validation.

Layout of a final dataset (e.g. data/buttons.hdf5)::

    data/                      attrs: fmvla_version, task, control_freq, wrench_freq, env_kwargs (JSON),
                                      total, num_demos, created, + extra root attrs
    data/demo_<i>/             attrs: instruction, target, seed, task, env_kwargs, layout, info (JSON),
                                      num_samples, num_wrench_samples, success, failure_reason
        actions (T,A) f4, states (T,S) f8, obs/<key> (T,...), wrench/{right,left} (N,6) f4,
        wrench/time (N,) f8, wrench/obs_index (T,) i8, wrench_clean/{right,left} (N,6) f4,
        events/<name> (T,) i4, event_times/<name> (n,) f8
    mask/train, mask/valid     demo names as fixed-length bytes

Generation writes one small "part" file per finished episode (parts_dir/seed_<seed>.hdf5, group
`episode` with the per-demo layout) and merges them at the end, so a kill loses at most the episode
in flight and a resumed run skips every seed already done or already failed.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

import fmvla
from fmvla.shapes import ARMS, JOINT_STATE_DIM, WRENCH_DIM
from fmvla.tasks.episode import Episode
from fmvla.utils import atomic_path, write_text_atomic

ROOT_REQUIRED = ("task", "control_freq", "wrench_freq", "env_kwargs")
ROOT_COMPUTED = ("fmvla_version", "total", "num_demos", "created")
DEMO_REQUIRED_KEYS = (
    "actions",
    "states",
    "obs/joint_state",
    "obs/time",
    "wrench/right",
    "wrench/left",
    "wrench/time",
    "wrench/obs_index",
)
DEMO_REQUIRED_ATTRS = ("instruction", "target", "seed")
IMAGE_COMPRESSION = {"compression": "gzip", "compression_opts": 4}

_PART_RE = re.compile(r"^seed_(\d+)\.hdf5$")
_FAILED_RE = re.compile(r"^failed_(\d+)\.json$")
_TEMP_RE = re.compile(r"^\..+\.tmp-(\d+)(\.\w+)?$")  # fmvla.utils.temp_path_for (older names: no suffix)
_DEMO_RE = re.compile(r"^demo_(\d+)$")


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or inconsistent; the message names file, demo and key."""


# ----------------------------------------------------------------------------- small helpers


def _json_default(obj):
    # Layouts and infos are built from numpy values more often than not; store them as plain JSON.
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _dumps(obj) -> str:
    return json.dumps(obj, default=_json_default)


def _attr_value(value):
    """HDF5 attrs hold scalars and strings natively; anything else (dicts, lists, None) goes in as JSON."""
    if isinstance(value, (str, bytes, bool, int, float, np.generic)):
        return value
    return _dumps(value)


def is_image(dtype, ndim: int) -> bool:
    """Whether an obs array (with its time axis) is camera frames: uint8 (T, H, W, C)."""
    return dtype == np.uint8 and ndim == 4


def demo_name(demo: str | int) -> str:
    return f"demo_{demo}" if isinstance(demo, (int, np.integer)) else str(demo)


def demo_names(data: h5py.Group) -> list[str]:
    """demo_<i> names in numeric order (h5py lists them alphabetically: demo_10 before demo_2)."""
    names = [k for k in data if _DEMO_RE.match(k)]
    return sorted(names, key=lambda k: int(_DEMO_RE.match(k).group(1)))


def part_name(seed: int) -> str:
    return f"seed_{int(seed):09d}.hdf5"


def failure_name(seed: int) -> str:
    return f"failed_{int(seed):09d}.json"


def _atomic_write_json(final: Path, obj) -> None:
    write_text_atomic(final, _dumps(obj))


# ----------------------------------------------------------------------------- one episode <-> group


def _write_arrays(group: h5py.Group, arrays: dict[str, np.ndarray], dtype=None) -> None:
    for key, arr in arrays.items():
        group.create_dataset(key, data=np.asarray(arr, dtype=dtype))


def _write_obs(group: h5py.Group, obs: dict[str, np.ndarray]) -> None:
    for key, arr in obs.items():
        arr = np.asarray(arr)
        if is_image(arr.dtype, arr.ndim) and arr.shape[0] > 0:
            # One frame per chunk: a data loader reads single frames without inflating the whole video.
            group.create_dataset(key, data=arr, chunks=(1, *arr.shape[1:]), **IMAGE_COMPRESSION)
        else:
            group.create_dataset(key, data=arr)


def write_episode_group(group: h5py.Group, ep: Episode) -> None:
    """Write one episode into an empty group (a final dataset's data/demo_<i> or a part's `episode`)."""
    a = group.attrs
    a["task"] = ep.task
    a["instruction"] = ep.instruction
    a["target"] = int(ep.target)
    a["seed"] = int(ep.seed)
    a["env_kwargs"] = _dumps(ep.env_kwargs)
    a["layout"] = _dumps(ep.layout)
    a["info"] = _dumps(ep.info)
    a["num_samples"] = ep.num_steps
    a["num_wrench_samples"] = ep.num_wrench_samples
    a["success"] = bool(ep.success)
    a["failure_reason"] = ep.failure_reason or ""

    group.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float32))
    group.create_dataset("states", data=np.asarray(ep.states, dtype=np.float64))
    _write_obs(group.create_group("obs"), ep.obs)
    wrench = group.create_group("wrench")
    _write_arrays(wrench, ep.wrench, np.float32)
    wrench.create_dataset("time", data=np.asarray(ep.wrench_time, dtype=np.float64))
    wrench.create_dataset("obs_index", data=np.asarray(ep.obs_wrench_index, dtype=np.int64))
    _write_arrays(group.create_group("wrench_clean"), ep.wrench_clean, np.float32)
    _write_arrays(group.create_group("events"), ep.events, np.int32)
    _write_arrays(group.create_group("event_times"), ep.event_times, np.float64)


def _read_arrays(group: h5py.Group | None, skip=()) -> dict[str, np.ndarray]:
    if group is None:
        return {}
    return {k: group[k][()] for k in group if k not in skip}


def read_episode_group(group: h5py.Group, *, load_images: bool = True) -> Episode:
    """Inverse of write_episode_group. With load_images=False image obs (uint8, 4-D) are left out."""
    a = group.attrs
    obs = {}
    for key, ds in group["obs"].items():
        if load_images or not is_image(ds.dtype, ds.ndim):
            obs[key] = ds[()]
    wrench_group = group["wrench"]
    return Episode(
        task=str(a["task"]),
        seed=int(a["seed"]),
        target=int(a["target"]),
        instruction=str(a["instruction"]),
        env_kwargs=json.loads(a["env_kwargs"]),
        layout=json.loads(a["layout"]),
        actions=group["actions"][()],
        states=group["states"][()],
        obs=obs,
        wrench=_read_arrays(wrench_group, skip=("time", "obs_index")),
        wrench_clean=_read_arrays(group.get("wrench_clean")),
        wrench_time=wrench_group["time"][()],
        obs_wrench_index=wrench_group["obs_index"][()],
        events=_read_arrays(group.get("events")),
        event_times=_read_arrays(group.get("event_times")),
        success=bool(a["success"]),
        failure_reason=str(a["failure_reason"]) or None,
        info=json.loads(a["info"]),
    )


def read_episode(path_or_file, demo: str | int, *, load_images: bool = True) -> Episode:
    """Read data/<demo> of a dataset (a path or an open h5py.File); demo is "demo_3" or 3."""
    if isinstance(path_or_file, h5py.Group):
        return _read_demo(path_or_file.file, demo, load_images)
    path = Path(path_or_file)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with h5py.File(path, "r") as f:
        return _read_demo(f, demo, load_images)


def _read_demo(f: h5py.File, demo: str | int, load_images: bool) -> Episode:
    name = demo_name(demo)
    if name not in f.get("data", {}):
        raise DatasetError(f"{f.filename}: no demo '{name}'")
    return read_episode_group(f["data"][name], load_images=load_images)


# ----------------------------------------------------------------------------- resumable parts


def write_part(parts_dir, ep: Episode) -> Path:
    """Atomically write one finished episode to parts_dir/seed_<seed:09d>.hdf5 and return that path."""
    parts_dir = Path(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    final = parts_dir / part_name(ep.seed)
    with atomic_path(final) as tmp:  # readers see either no part or a complete one, never half of one
        with h5py.File(tmp, "w") as f:
            write_episode_group(f.create_group("episode"), ep)
    return final


def record_failure(parts_dir, seed: int, reason: str, info: dict) -> Path:
    """Atomically record that `seed` failed, so a resumed run skips it and can count failures."""
    parts_dir = Path(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    final = parts_dir / failure_name(seed)
    record = {
        "seed": int(seed),
        "reason": reason,
        "info": info,
        "time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    _atomic_write_json(final, record)
    return final


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # our own leftovers are stale: this process is not writing while it scans
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    return True


def _drop(path: Path, why: str) -> None:
    warnings.warn(f"{path}: {why}; deleting it so the episode is regenerated", stacklevel=3)
    path.unlink(missing_ok=True)


def _part_ok(path: Path) -> str | None:
    """None if the part is complete, else why not."""
    try:
        with h5py.File(path, "r") as f:
            return None if isinstance(f.get("episode"), h5py.Group) else "part has no 'episode' group"
    except OSError as e:
        return f"part is truncated or not a valid HDF5 file ({e})"


def scan_parts(parts_dir) -> tuple[dict[int, Path], dict[int, dict]]:
    """Finished parts by seed and recorded failures (the JSON contents) by seed, both sorted by seed.

    Stale temp files (their writer is gone) are deleted; a part or failure record that cannot be read
    is deleted with a warning, so that seed counts as not done.
    """
    parts_dir = Path(parts_dir)
    parts: dict[int, Path] = {}
    failures: dict[int, dict] = {}
    if not parts_dir.is_dir():
        return parts, failures
    for path in sorted(parts_dir.iterdir()):
        name = path.name
        if m := _TEMP_RE.match(name):
            # A live pid is a parallel worker still writing: leave its file alone.
            if not _pid_alive(int(m.group(1))):
                path.unlink(missing_ok=True)
        elif m := _PART_RE.match(name):
            why = _part_ok(path)
            if why is None:
                parts[int(m.group(1))] = path
            else:
                _drop(path, why)
        elif m := _FAILED_RE.match(name):
            try:
                failures[int(m.group(1))] = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                _drop(path, f"unreadable failure record ({e})")
    return dict(sorted(parts.items())), dict(sorted(failures.items()))


# ----------------------------------------------------------------------------- merge


def file_task(path) -> str:
    """The task a dataset file holds (its root `task` attribute), without reading any demo."""
    with h5py.File(path, "r") as f:
        if "data" not in f or "task" not in f["data"].attrs:
            raise DatasetError(f"{path}: no data/ group with a 'task' attribute (not an fmvla dataset)")
        return str(f["data"].attrs["task"])


def file_env_kwargs(path) -> dict:
    """The env settings a dataset file's demos were recorded with (root `env_kwargs`; {} when none were kept)."""
    with h5py.File(path, "r") as f:
        if "data" not in f or "env_kwargs" not in f["data"].attrs:
            raise DatasetError(f"{path}: no data/ group with an 'env_kwargs' attribute (not an fmvla dataset)")
        return _env_kwargs(path, f["data"].attrs["env_kwargs"])


def _env_kwargs(path, raw) -> dict:
    try:
        return dict(json.loads(raw))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: data attr 'env_kwargs' is not valid JSON ({e})") from e


def split_demos(names: list[str], valid_fraction: float = 0.1, split_seed: int = 0) -> tuple[list, list]:
    """Deterministic train/valid split; at least one valid demo when there are two or more demos."""
    if not 0.0 <= valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    n = len(names)
    n_valid = 0
    if n >= 2 and valid_fraction > 0:
        n_valid = min(max(int(round(valid_fraction * n)), 1), n - 1)  # keep >= 1 on both sides
    perm = np.random.default_rng(split_seed).permutation(n)
    valid_idx = set(perm[:n_valid].tolist())
    train = [nm for i, nm in enumerate(names) if i not in valid_idx]
    valid = [nm for i, nm in enumerate(names) if i in valid_idx]
    return train, valid


def _mask_array(names: list[str]) -> np.ndarray:
    return np.array([nm.encode() for nm in names], dtype="S") if names else np.zeros(0, dtype="S8")


def _write_masks(f: h5py.File, train: list[str], valid: list[str]) -> None:
    f.create_dataset("mask/train", data=_mask_array(train))
    f.create_dataset("mask/valid", data=_mask_array(valid))


def _check_root_attrs(out_path: Path, root_attrs: dict) -> None:
    missing = [k for k in ROOT_REQUIRED if k not in root_attrs]
    if missing:
        raise ValueError(f"{out_path}: root_attrs is missing required keys {missing}")
    computed = [k for k in ROOT_COMPUTED if k in root_attrs]
    if computed:
        raise ValueError(f"{out_path}: root_attrs must not set computed keys {computed}")


def _write_root_attrs(data: h5py.Group, root_attrs: dict, total: int, num_demos: int) -> None:
    a = data.attrs
    a["fmvla_version"] = fmvla.__version__
    a["task"] = str(root_attrs["task"])
    a["control_freq"] = float(root_attrs["control_freq"])
    a["wrench_freq"] = float(root_attrs["wrench_freq"])
    env_kwargs = root_attrs["env_kwargs"]
    a["env_kwargs"] = env_kwargs if isinstance(env_kwargs, str) else _dumps(env_kwargs)
    a["total"] = int(total)
    a["num_demos"] = int(num_demos)
    a["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    for key, value in root_attrs.items():
        if key not in ROOT_REQUIRED:
            a[key] = _attr_value(value)


def _copy_parts(data: h5py.Group, part_paths: list[Path], task: str) -> int:
    total = 0
    for i, part in enumerate(part_paths):
        with h5py.File(part, "r") as src:
            if "episode" not in src:
                raise DatasetError(f"{part}: part has no 'episode' group")
            ep_task = src["episode"].attrs.get("task")
            if ep_task != task:  # one dataset, one task: mixing them is always a caller bug
                raise ValueError(f"{part}: episode task {ep_task!r} != dataset task {task!r}")
            src.copy(src["episode"], data, name=f"demo_{i}")  # keeps image chunking and compression
            total += int(src["episode"].attrs["num_samples"])
    return total


def merge_parts(
    out_path,
    part_paths: list[Path],
    *,
    root_attrs: dict,
    valid_fraction: float = 0.1,
    split_seed: int = 0,
) -> Path:
    """Merge part files (in the given order) into the final dataset at out_path, atomically."""
    out_path = Path(out_path)
    _check_root_attrs(out_path, root_attrs)
    if not part_paths:
        raise ValueError(f"{out_path}: no parts to merge")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total = _copy_parts(data, [Path(p) for p in part_paths], str(root_attrs["task"]))
            _write_root_attrs(data, root_attrs, total, len(part_paths))
            _write_masks(f, *split_demos(demo_names(data), valid_fraction, split_seed))
    return out_path


def write_episodes(out_path, episodes, *, root_attrs: dict, names: list[str] | None = None,
                   masks: dict[str, list[str]] | None = None, valid_fraction: float = 0.1, split_seed: int = 0) -> Path:
    """Write Episodes (an iterable: one in memory at a time) as a final dataset at out_path, atomically.

    `names` are the demo names in order (default demo_0, demo_1, ...); `masks` {"train": [...], "valid":
    [...]} over those names, or a deterministic split by `valid_fraction` when None."""
    out_path = Path(out_path)
    _check_root_attrs(out_path, root_attrs)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            written, total = [], 0
            for i, ep in enumerate(episodes):
                if ep.task != str(root_attrs["task"]):
                    raise ValueError(f"{out_path}: episode task {ep.task!r} != dataset task {root_attrs['task']!r}")
                name = names[i] if names is not None else demo_name(i)
                write_episode_group(data.create_group(name), ep)
                written.append(name)
                total += ep.num_steps
            if not written:
                raise ValueError(f"{out_path}: no episodes to write")
            _write_root_attrs(data, root_attrs, total, len(written))
            if masks is None:
                train, valid = split_demos(written, valid_fraction, split_seed)
            else:
                unknown = sorted((set(masks.get("train", [])) | set(masks.get("valid", []))) - set(written))
                if unknown:
                    raise ValueError(f"{out_path}: masks name demos that were not written: {unknown[:5]}")
                train, valid = list(masks.get("train", [])), list(masks.get("valid", []))
            _write_masks(f, train, valid)
    return out_path


# ----------------------------------------------------------------------------- validation


def _require(path: Path, group: h5py.Group, key: str, where: str = ""):
    if key not in group:
        prefix = f"{where} is missing" if where else "missing"
        raise DatasetError(f"{path}: {prefix} '{key}'")
    return group[key]


def _check_len(path: Path, demo: str, key: str, ds, length: int, what: str) -> None:
    if ds.ndim == 0 or ds.shape[0] != length:
        raise DatasetError(f"{path}: {demo} '{key}' has shape {ds.shape}, expected length {length} ({what})")


def _check_cols(path: Path, demo: str, key: str, ds, cols: int) -> None:
    if ds.ndim != 2 or ds.shape[1] != cols:
        raise DatasetError(f"{path}: {demo} '{key}' has shape {ds.shape}, expected (*, {cols})")


def check_finite(path: Path, demo: str, key: str, ds) -> None:
    """A float array with no NaN/inf; the dtype is checked first (a string or integer array is named, not
    a TypeError from isfinite)."""
    if ds.dtype.kind != "f":
        raise DatasetError(f"{path}: {demo} '{key}' has dtype {ds.dtype}, expected floating point (float32)")
    arr = ds[()]
    if arr.ndim == 0 or arr.shape[0] == 0:
        return
    bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    if bad.any():
        idx = int(np.flatnonzero(bad)[0])
        raise DatasetError(f"{path}: {demo} '{key}' has NaN/inf at sample {idx}: {arr[idx]}")


def _check_wrench(path: Path, demo: str, g: h5py.Group, T: int) -> int:
    N = g["wrench/time"].shape[0] if g["wrench/time"].ndim == 1 else -1
    if N < 1:
        raise DatasetError(
            f"{path}: {demo} 'wrench/time' has shape {g['wrench/time'].shape}, expected (N>0,)"
        )
    keys = [f"wrench/{arm}" for arm in ARMS] + [f"wrench_clean/{k}" for k in g.get("wrench_clean", {})]
    for key in keys:
        _check_cols(path, demo, key, g[key], WRENCH_DIM)
        _check_len(path, demo, key, g[key], N, "wrench samples")
        check_finite(path, demo, key, g[key])
    check_finite(path, demo, "wrench/time", g["wrench/time"])
    index = g["wrench/obs_index"]
    _check_len(path, demo, "wrench/obs_index", index, T, "steps")
    idx = index[()]
    if idx.size and (idx.min() < 0 or idx.max() >= N):
        raise DatasetError(f"{path}: {demo} 'wrench/obs_index' outside [0, {N}): [{idx.min()}, {idx.max()}]")
    if np.any(np.diff(idx) < 0):
        step = int(np.flatnonzero(np.diff(idx) < 0)[0]) + 1
        raise DatasetError(f"{path}: {demo} 'wrench/obs_index' decreases at step {step}")
    return N


def _check_obs(path: Path, demo: str, g: h5py.Group, T: int) -> dict[str, tuple]:
    shapes = {}
    for key, ds in g["obs"].items():
        _check_len(path, demo, f"obs/{key}", ds, T, "steps")
        shapes[key] = (tuple(ds.shape[1:]), ds.dtype)  # images: shape and dtype only, never read
        if not is_image(ds.dtype, ds.ndim):  # what Stage 2 reads as numbers must be numbers
            check_finite(path, demo, f"obs/{key}", ds)
    _check_cols(path, demo, "obs/joint_state", g["obs/joint_state"], JOINT_STATE_DIM)
    if g["obs/time"].ndim != 1:
        raise DatasetError(f"{path}: {demo} 'obs/time' has shape {g['obs/time'].shape}, expected ({T},)")
    return shapes


def _check_events(path: Path, demo: str, g: h5py.Group, T: int) -> dict[str, int]:
    for key, ds in g.get("events", {}).items():
        _check_len(path, demo, f"events/{key}", ds, T, "steps")
    counts = {}
    for key, ds in g.get("event_times", {}).items():
        if ds.ndim != 1:
            raise DatasetError(f"{path}: {demo} 'event_times/{key}' has shape {ds.shape}, expected (n,)")
        counts[key] = int(ds.shape[0])
    return counts


def _check_demo(path: Path, demo: str, g: h5py.Group) -> dict:
    for key in DEMO_REQUIRED_KEYS:
        _require(path, g, key, demo)
    for key in DEMO_REQUIRED_ATTRS:
        if key not in g.attrs:
            raise DatasetError(f"{path}: {demo} is missing attr '{key}'")
    actions = g["actions"]
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise DatasetError(f"{path}: {demo} 'actions' has shape {actions.shape}, expected (T>0, A)")
    T = actions.shape[0]
    if "num_samples" in g.attrs and int(g.attrs["num_samples"]) != T:
        raise DatasetError(f"{path}: {demo} attr num_samples={g.attrs['num_samples']} but 'actions' has {T}")
    check_finite(path, demo, "actions", actions)
    _check_len(path, demo, "states", g["states"], T, "steps")
    return {
        "T": T,
        "N": _check_wrench(path, demo, g, T),
        "obs": _check_obs(path, demo, g, T),
        "events": _check_events(path, demo, g, T),
        "target": int(g.attrs["target"]),
    }


def _check_masks(path: Path, f: h5py.File, demos: set[str]) -> dict[str, list[str]]:
    mask = _require(path, f, "mask")
    masks = {}
    for key in ("train", "valid"):
        _require(path, mask, key, "mask")
    for key, ds in mask.items():
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in ds[()]]
        unknown = sorted(set(names) - demos)
        if unknown:
            raise DatasetError(f"{path}: 'mask/{key}' names demos that do not exist: {unknown[:5]}")
        masks[key] = names
    overlap = sorted(set(masks["train"]) & set(masks["valid"]))
    if overlap:
        raise DatasetError(f"{path}: mask/train and mask/valid share demos {overlap[:5]}")
    return masks


def _root_attrs(path: Path, data: h5py.Group) -> dict:
    for key in ROOT_REQUIRED + ROOT_COMPUTED:
        if key not in data.attrs:
            raise DatasetError(f"{path}: group 'data' is missing attr '{key}'")
    attrs = {k: data.attrs[k] for k in data.attrs}
    _env_kwargs(path, attrs["env_kwargs"])  # refused here if it is not valid JSON
    return attrs


def _check_same_obs(path: Path, demos: list[str], stats: list[dict]) -> dict[str, tuple]:
    # A data loader stacks demos: every demo must carry the same obs keys with the same per-step shapes.
    first = stats[0]["obs"]
    for name, s in zip(demos[1:], stats[1:], strict=True):
        diff = sorted(k for k in set(first) | set(s["obs"]) if first.get(k) != s["obs"].get(k))
        if diff:
            theirs = {k: s["obs"].get(k) for k in diff[:4]}
            raise DatasetError(f"{path}: {name} obs differ from {demos[0]} at {diff[:4]}: {theirs}")
    return first


def validate_dataset(path) -> dict:
    """Check a final dataset's structure and consistency; return a summary dict (see format_summary)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: truncated or not a valid HDF5 file ({e})") from e
    with f:
        try:
            return _validate_open(path, f)
        except OSError as e:  # a damaged file can open fine and fail only when a dataset is read
            raise DatasetError(f"{path}: truncated or corrupt HDF5 file ({e})") from e


def _validate_open(path: Path, f: h5py.File) -> dict:
    data = _require(path, f, "data")
    attrs = _root_attrs(path, data)
    demos = demo_names(data)
    if not demos:
        raise DatasetError(f"{path}: group 'data' holds no demo_<i> groups")
    if int(attrs["num_demos"]) != len(demos):
        raise DatasetError(f"{path}: attr num_demos={attrs['num_demos']} but {len(demos)} demo groups")
    stats = [_check_demo(path, name, data[name]) for name in demos]
    total = sum(s["T"] for s in stats)
    if int(attrs["total"]) != total:
        raise DatasetError(f"{path}: attr total={attrs['total']} but demos hold {total} steps")
    obs = _check_same_obs(path, demos, stats)
    masks = _check_masks(path, f, set(demos))
    return _summary(path, attrs, stats, obs, masks)


def _summary(path: Path, attrs: dict, stats: list[dict], obs: dict, masks: dict) -> dict:
    durations = np.array([s["T"] for s in stats], dtype=float) / float(attrs["control_freq"])
    event_names = sorted({name for s in stats for name in s["events"]})
    return {
        "path": str(path),
        "task": str(attrs["task"]),
        "fmvla_version": str(attrs["fmvla_version"]),
        "control_freq": float(attrs["control_freq"]),
        "wrench_freq": float(attrs["wrench_freq"]),
        "num_demos": len(stats),
        "total_steps": int(sum(s["T"] for s in stats)),
        "targets": dict(sorted(Counter(s["target"] for s in stats).items())),
        "duration_s": {
            "mean": float(durations.mean()),
            "min": float(durations.min()),
            "max": float(durations.max()),
        },
        "wrench_samples": int(sum(s["N"] for s in stats)),
        "obs": {key: shape for key, (shape, _dtype) in obs.items()},
        "cameras": sorted(
            k.removesuffix("_rgb") for k, (shape, dt) in obs.items() if is_image(dt, 1 + len(shape))
        ),
        "events": {name: float(np.mean([s["events"].get(name, 0) for s in stats])) for name in event_names},
        "train": len(masks["train"]),
        "valid": len(masks["valid"]),
        "file_size_mb": path.stat().st_size / 1e6,
    }


def format_summary(summary: dict) -> str:
    """Readable multi-line text of a validate_dataset summary."""
    d = summary["duration_s"]
    lines = [
        f"dataset   {summary['path']}  ({summary['file_size_mb']:.1f} MB, fmvla {summary['fmvla_version']})",
        f"task      {summary['task']}  "
        f"(control {summary['control_freq']:g} Hz, wrench {summary['wrench_freq']:g} Hz)",
        f"demos     {summary['num_demos']}  (train {summary['train']}, valid {summary['valid']})",
        f"steps     {summary['total_steps']}  (wrench samples {summary['wrench_samples']})",
        f"duration  mean {d['mean']:.1f} s, min {d['min']:.1f} s, max {d['max']:.1f} s",
        "targets   " + ", ".join(f"{t}: {n}" for t, n in summary["targets"].items()),
        "cameras   " + (", ".join(summary["cameras"]) or "none"),
        "obs",
    ]
    lines += [f"  {key:<16} {shape}" for key, shape in summary["obs"].items()]
    lines.append("events (mean per demo)" if summary["events"] else "events    none")
    lines += [f"  {name:<16} {mean:.2f}" for name, mean in summary["events"].items()]
    return "\n".join(lines)
