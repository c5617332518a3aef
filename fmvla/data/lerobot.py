"""LeRobot v3 datasets in and out: fmvla's HDF5 demos as a LeRobot dataset, and back.

Both directions go through LeRobot's own dataset code (`LeRobotDataset.create / add_frame / save_episode`
to write, `LeRobotDataset(repo_id, root=...)` to read), from the standalone `lerobot-dataset` package
(import name `ledataset`): the `lerobot` package pins torch < 2.11 and wandb < 0.25, which our stack
cannot share, so it lives in its own venv (`make lerobot-env`; `fmvla export-lerobot` runs there).

The wrench convention (LeRobot has no wrench key):

- ``observation.wrench``: (S, 12) float32 per frame, every sample of both wrists' 6-axis F/T sensors in
  the 1/fps seconds that end at the frame, oldest first, S = wrench rate / fps (5 at 100 Hz and 20 fps);
  channels right_fx right_fy right_fz right_mx right_my right_mz left_fx ... left_mz (fmvla.shapes
  .WRENCH_NAMES). Row S-1 is the sample at the frame's own time. Frame 0 has one real sample (the
  episode's first), repeated in its S rows.
- ``observation.effort``: (12,) the newest sample (row S-1), for readers that expect one vector a frame.
- The samples after the last frame (the last action's), which no frame holds, go in meta/fmvla.json
  with the other simulator-only facts, so an export reads back exactly.

Other keys: ``action`` (14), ``observation.state`` (16 joint state), ``observation.eef_pose`` (14),
``observation.environment_state`` (the visible object state), ``observation.images.<cam>`` when rendered,
``task`` (the instruction); simulator-only per-frame data under ``sim.*`` (flat MuJoCo state, noise-free
wrench, event counts). Train and valid demos are written in that order and named as LeRobot `splits`.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np

from fmvla.data.store import DatasetError, demo_names, is_image, read_episode, validate_dataset, write_episodes
from fmvla.paths import REPO_ROOT
from fmvla.shapes import ACTION_DIM, ACTION_NAMES, EEF_POSE_NAMES, JOINT_STATE_DIM, JOINT_STATE_NAMES, WRENCH_NAMES
from fmvla.tasks.episode import Episode
from fmvla.utils import temp_path_for, write_json_atomic

SIDECAR = "meta/fmvla.json"  # fmvla's facts a LeRobot dataset has no place for
SIDECAR_FORMAT = "fmvla-lerobot/1"
WRENCH_KEY = "observation.wrench"
EFFORT_KEY = "observation.effort"
IMAGE_PREFIX = "observation.images."
EVENT_PREFIX = "sim.events."
IMAGE_MODES = ("png", "video")  # png: LeRobot's `image` dtype, lossless; video: its AV1 mp4 files


def lerobot_python() -> Path:
    """The Python with LeRobot's dataset code: $FMVLA_LEROBOT_PYTHON, else the checkout's .venv-lerobot."""
    return Path(os.environ.get("FMVLA_LEROBOT_PYTHON") or REPO_ROOT / ".venv-lerobot" / "bin" / "python")


def lerobot_here() -> bool:
    """Whether this Python can import LeRobot's dataset code."""
    return importlib.util.find_spec("ledataset") is not None


def require_lerobot():
    """LeRobot's dataset class, or an error that says how to get it."""
    try:
        from ledataset.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise ImportError("LeRobot's dataset code (package lerobot-dataset 0.4.4, import name ledataset) is not in "
                          "this Python: `make lerobot-env` creates .venv-lerobot with it, and `fmvla export-lerobot`"
                          f" / `fmvla import-lerobot` run there ({e})") from e
    import datasets

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local root only: never ask the hub
    datasets.disable_progress_bars()
    return LeRobotDataset


# ----------------------------------------------------------------------------- wrench <-> frames


def wrench_frames(ep: Episode, samples_per_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """An episode's 100 Hz wrench -> per frame (T, S, 12) windows ending at each obs, and the samples after
    the last obs (n, 12) that no frame holds. Needs obs t's sample at index t x S (the recorder's clock)."""
    stream = np.concatenate([ep.wrench["right"], ep.wrench["left"]], axis=1)
    return _windows(stream, ep.obs_wrench_index, samples_per_frame, "wrench")


def _windows(stream: np.ndarray, obs_index: np.ndarray, s: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    T = len(obs_index)
    expected = np.arange(T) * s
    if not np.array_equal(obs_index, expected):
        bad = int(np.flatnonzero(obs_index != expected)[0])
        raise DatasetError(f"{what}: obs {bad} has sample {obs_index[bad]}, expected {expected[bad]} "
                           f"({s} samples per frame from sample 0): a LeRobot frame holds a fixed window")
    padded = np.concatenate([np.repeat(stream[:1], s - 1, axis=0), stream[: (T - 1) * s + 1]])
    return padded.reshape(T, s, -1), stream[(T - 1) * s + 1:]


def stream_from_frames(frames: np.ndarray, tail: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `wrench_frames`: (T, S, C) windows [+ tail (n, C)] -> the stream (N, C) and each frame's
    newest sample index (T,)."""
    T, s = frames.shape[:2]
    parts = [frames[0, -1:], frames[1:].reshape(-1, frames.shape[2])]
    if tail is not None and len(tail):
        parts.append(tail)
    return np.concatenate(parts), np.arange(T, dtype=np.int64) * s


# ----------------------------------------------------------------------------- export


def _feature(dtype: str, shape, names=None) -> dict:
    return {"dtype": dtype, "shape": tuple(int(x) for x in shape), "names": list(names) if names is not None else None}


def _features(ep: Episode, samples_per_frame: int, images: str) -> dict:
    obs = ep.obs
    feats = {
        "action": _feature("float32", (ACTION_DIM,), ACTION_NAMES),
        "observation.state": _feature("float32", (JOINT_STATE_DIM,), JOINT_STATE_NAMES),
        WRENCH_KEY: _feature("float32", (samples_per_frame, len(WRENCH_NAMES)), None),
        EFFORT_KEY: _feature("float32", (len(WRENCH_NAMES),), WRENCH_NAMES),
        "sim.wrench_clean": _feature("float32", (samples_per_frame, len(WRENCH_NAMES)), None),
        "sim.state": _feature("float64", (ep.states.shape[1],), None),
    }
    if "eef_pose" in obs:
        feats["observation.eef_pose"] = _feature("float32", (obs["eef_pose"].shape[1],), EEF_POSE_NAMES)
    if "object_state" in obs:
        feats["observation.environment_state"] = _feature("float32", (obs["object_state"].shape[1],), None)
    for key, arr in obs.items():
        if is_image(arr.dtype, arr.ndim):
            feats[IMAGE_PREFIX + key.removesuffix("_rgb")] = _feature(
                "video" if images == "video" else "image", arr.shape[1:], ("height", "width", "channels"))
    for name in ep.events:
        feats[EVENT_PREFIX + name] = _feature("int32", (1,), None)
    return feats


def _frames(ep: Episode, feats: dict, samples_per_frame: int):
    wrench, _ = wrench_frames(ep, samples_per_frame)
    clean = np.concatenate([ep.wrench_clean["right"], ep.wrench_clean["left"]], axis=1)
    clean, _ = _windows(clean, ep.obs_wrench_index, samples_per_frame, "wrench_clean")
    for t in range(ep.num_steps):
        frame = {"action": ep.actions[t].astype(np.float32), "observation.state": ep.obs["joint_state"][t].astype(np.float32),
                 WRENCH_KEY: wrench[t].astype(np.float32), EFFORT_KEY: wrench[t, -1].astype(np.float32),
                 "sim.wrench_clean": clean[t].astype(np.float32), "sim.state": ep.states[t].astype(np.float64),
                 "task": ep.instruction}
        if "observation.eef_pose" in feats:
            frame["observation.eef_pose"] = ep.obs["eef_pose"][t].astype(np.float32)
        if "observation.environment_state" in feats:
            frame["observation.environment_state"] = ep.obs["object_state"][t].astype(np.float32)
        for key in feats:
            if key.startswith(IMAGE_PREFIX):
                frame[key] = ep.obs[key.removeprefix(IMAGE_PREFIX) + "_rgb"][t]
            elif key.startswith(EVENT_PREFIX):
                frame[key] = np.array([ep.events[key.removeprefix(EVENT_PREFIX)][t]], dtype=np.int32)
        yield frame


def _episode_facts(name: str, ep: Episode, samples_per_frame: int) -> dict:
    _, tail = wrench_frames(ep, samples_per_frame)
    clean = np.concatenate([ep.wrench_clean["right"], ep.wrench_clean["left"]], axis=1)
    _, clean_tail = _windows(clean, ep.obs_wrench_index, samples_per_frame, "wrench_clean")
    return {"demo": name, "seed": ep.seed, "target": ep.target, "instruction": ep.instruction, "env_kwargs": ep.env_kwargs,
            "layout": ep.layout, "info": ep.info, "success": ep.success, "failure_reason": ep.failure_reason,
            "event_times": {k: v.tolist() for k, v in ep.event_times.items()},
            "wrench_tail": tail.tolist(), "wrench_clean_tail": clean_tail.tolist()}


def export_lerobot(path, out, *, repo_id: str | None = None, images: str = "png", overwrite: bool = False,
                   progress: bool = True) -> dict:
    """Write the fmvla dataset at `path` as a LeRobot v3 dataset in the folder `out` (atomically: a
    failed or killed export leaves no folder at `out`). Returns a summary."""
    LeRobotDataset = require_lerobot()
    from ledataset.datasets.utils import write_info

    path, out = Path(path), Path(out)
    if images not in IMAGE_MODES:
        raise ValueError(f"images={images!r}: expected one of {IMAGE_MODES}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    summary = validate_dataset(path)
    with h5py.File(path, "r") as f:
        data = f["data"]
        root = {k: _plain(v) for k, v in data.attrs.items()}
        fps, rate = float(root["control_freq"]), float(root["wrench_freq"])
        if fps != int(fps) or rate % fps:
            raise DatasetError(f"{path}: control_freq {fps} and wrench_freq {rate}: a LeRobot frame needs an integer "
                               "fps and a whole number of wrench samples per frame")
        s = int(rate // fps)
        train = [n.decode() for n in f["mask/train"][()]] if "mask/train" in f else demo_names(data)
        valid = [n.decode() for n in f["mask/valid"][()]] if "mask/valid" in f else []
        order = train + [n for n in valid if n not in train]
        order += [n for n in demo_names(data) if n not in order]
    tmp = temp_path_for(out)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        first = read_episode(path, order[0])
        feats = _features(first, s, images)
        ds = LeRobotDataset.create(repo_id or f"fmvla/{root['task']}", fps=int(fps), features=copy.deepcopy(feats), root=tmp,
                                   robot_type=f"fmvla_{root['task']}", use_videos=images == "video")
        facts = []
        for i, name in enumerate(order):
            ep = first if i == 0 else read_episode(path, name)
            if _features(ep, s, images) != feats:
                raise DatasetError(f"{path}: {name} has other keys or shapes than {order[0]}: one LeRobot dataset, one layout")
            for frame in _frames(ep, feats, s):
                ds.add_frame(frame)
            ds.save_episode()
            facts.append(_episode_facts(name, ep, s))
            if progress:
                print(f"\rexport {i + 1}/{len(order)} episodes", end="", flush=True)
        ds.finalize()
        n_train = len([n for n in order if n in train])
        ds.meta.info["splits"] = {"train": f"0:{n_train}", **({"valid": f"{n_train}:{len(order)}"} if n_train < len(order) else {})}
        write_info(ds.meta.info, tmp)
        root_attrs = {k: v for k, v in root.items() if k not in ("total", "num_demos", "created", "fmvla_version")}
        write_json_atomic(tmp / SIDECAR, {"format": SIDECAR_FORMAT, "source": str(path), "samples_per_frame": s,
                                          "root_attrs": root_attrs, "episodes": facts})
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if progress:
            print()
    return {"out": str(out), "episodes": len(order), "frames": summary["total_steps"], "fps": int(fps),
            "wrench_samples_per_frame": s, "images": images, "features": sorted(feats)}


# ----------------------------------------------------------------------------- import


def _plain(value):
    """HDF5 attribute values -> JSON values."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _split_masks(info: dict, names: list[str]) -> dict[str, list[str]] | None:
    splits = info.get("splits") or {}
    if "valid" not in splits and "val" not in splits:
        return None
    out = {}
    for ours, theirs in (("train", "train"), ("valid", "valid" if "valid" in splits else "val")):
        lo, hi = (int(x) for x in str(splits.get(theirs, "0:0")).split(":"))
        out[ours] = names[lo:hi]
    return out


def _wrench_of(batch: dict, feats: dict, root: Path) -> tuple[np.ndarray, int]:
    """(T, S, 12) wrench windows of one episode's frames and S, from observation.wrench or a per-frame vector."""
    if WRENCH_KEY in feats:
        frames = np.asarray(batch[WRENCH_KEY], dtype=np.float32)
        if frames.ndim != 3 or frames.shape[2] != len(WRENCH_NAMES):
            raise DatasetError(f"{root}: '{WRENCH_KEY}' has shape {frames.shape[1:]} per frame, expected (S, {len(WRENCH_NAMES)})")
        return frames, frames.shape[1]
    for key in (EFFORT_KEY, "observation.wrench_newest", "observation.force"):
        if key in feats:
            vec = np.asarray(batch[key], dtype=np.float32)
            if vec.ndim != 2 or vec.shape[1] != len(WRENCH_NAMES):
                raise DatasetError(f"{root}: '{key}' has shape {vec.shape[1:]} per frame, expected ({len(WRENCH_NAMES)},) "
                                   f"({', '.join(WRENCH_NAMES[:3])}, ... both wrists)")
            return vec[:, None, :], 1
    raise DatasetError(f"{root}: no wrench: expected '{WRENCH_KEY}' (S, 12) per frame or '{EFFORT_KEY}' (12,)")


def _decode_video(path: Path, start_s: float, n: int, fps: float) -> np.ndarray:
    """n RGB frames (n, H, W, 3) uint8 of an mp4 from `start_s` on, by PyAV (LeRobot's own decoders need
    torchcodec with a system FFmpeg, or torchvision's VideoReader, which torchvision 0.29 no longer has)."""
    import av

    want = np.rint((start_s + np.arange(n) / fps) * fps).astype(np.int64)  # frame numbers on the file's clock
    frames = {}
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            k = int(round(float(frame.pts * stream.time_base) * fps))
            if k > want[-1]:
                break
            if k >= want[0]:
                frames[k] = frame.to_ndarray(format="rgb24")
    missing = [int(k) for k in want if k not in frames]
    if missing:
        raise DatasetError(f"{path}: no video frame at {missing[0] / fps:.3f} s ({len(missing)} of {n} frames missing)")
    return np.stack([frames[int(k)] for k in want])


def _images_of(ds, feats: dict, i: int, n: int, batch: dict) -> dict[str, np.ndarray]:
    out = {}
    for key, ft in feats.items():
        if not key.startswith(IMAGE_PREFIX):
            continue
        cam = key.removeprefix(IMAGE_PREFIX) + "_rgb"
        if ft["dtype"] == "image":
            out[cam] = np.stack([np.asarray(im, dtype=np.uint8) for im in batch[key]])
        else:
            start = float(ds.meta.episodes[i][f"videos/{key}/from_timestamp"])
            out[cam] = _decode_video(ds.root / ds.meta.get_video_file_path(i, key), start, n, float(ds.meta.fps))
    return out


def import_lerobot(root, out, *, task: str | None = None, valid_fraction: float = 0.1, overwrite: bool = False) -> dict:
    """Write the LeRobot dataset in folder `root` as an fmvla HDF5 dataset at `out`; returns a summary.
    An fmvla export reads back exactly (its meta/fmvla.json restores what LeRobot has no key for)."""
    LeRobotDataset = require_lerobot()
    root, out = Path(root), Path(out)
    if not (root / "meta" / "info.json").is_file():
        raise DatasetError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    sidecar_path = root / SIDECAR
    sidecar = json.loads(sidecar_path.read_text()) if sidecar_path.is_file() else None
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    feats, fps = ds.meta.features, float(ds.meta.fps)
    for key, width in (("action", ACTION_DIM), ("observation.state", JOINT_STATE_DIM)):
        if key not in feats:
            raise DatasetError(f"{root}: no '{key}' feature (fmvla needs {key} of {width} values a frame)")
        if tuple(feats[key]["shape"]) != (width,):
            raise DatasetError(f"{root}: '{key}' has shape {tuple(feats[key]['shape'])}, expected ({width},)")
    hf = ds.hf_dataset.with_format(None)
    episodes = ds.meta.episodes
    facts = sidecar["episodes"] if sidecar else [{} for _ in range(len(episodes))]
    if len(facts) != len(episodes):
        raise DatasetError(f"{sidecar_path}: {len(facts)} episodes, but the dataset has {len(episodes)}")
    task = task or (sidecar["root_attrs"]["task"] if sidecar else str(ds.meta.robot_type or "robot"))
    first = _wrench_of(hf[0:1], feats, root)[1]
    task_text = {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    if WRENCH_KEY not in feats:
        warnings.warn(f"{root}: only a per-frame wrench vector: the wrench is stored at the frame rate ({fps:g} Hz), "
                      "not fmvla's 100 Hz; the history pipeline resamples it", stacklevel=2)
    rate = first * fps

    def episode(i: int) -> Episode:
        lo, hi = int(episodes[i]["dataset_from_index"]), int(episodes[i]["dataset_to_index"])
        fact, batch = facts[i], hf[lo:hi]
        col = lambda key, dtype: np.asarray(batch[key], dtype=dtype)  # noqa: E731
        frames, s = _wrench_of(batch, feats, root)
        if s != first:
            raise DatasetError(f"{root}: episode {i} has {s} wrench samples a frame, episode 0 has {first}")
        tail = np.asarray(fact.get("wrench_tail", np.zeros((0, frames.shape[2]))), dtype=np.float32).reshape(-1, frames.shape[2])
        stream, index = stream_from_frames(frames, tail)
        if "sim.wrench_clean" in feats:
            ctail = np.asarray(fact.get("wrench_clean_tail", []), dtype=np.float32).reshape(-1, frames.shape[2])
            clean, _ = stream_from_frames(col("sim.wrench_clean", np.float32), ctail)
        else:
            clean = stream
        T = hi - lo
        obs = {"joint_state": col("observation.state", np.float32),
               "time": np.arange(T, dtype=np.float64) / fps}
        if "observation.eef_pose" in feats:
            obs["eef_pose"] = col("observation.eef_pose", np.float32)
        if "observation.environment_state" in feats:
            obs["object_state"] = col("observation.environment_state", np.float32)
        obs.update(_images_of(ds, feats, i, T, batch))
        events = {k.removeprefix(EVENT_PREFIX): col(k, np.int32).reshape(T) for k in feats if k.startswith(EVENT_PREFIX)}
        states = col("sim.state", np.float64) if "sim.state" in feats else np.zeros((T, 0), dtype=np.float64)
        half = stream.shape[1] // 2
        instruction = fact.get("instruction") or task_text[int(batch["task_index"][0])]
        return Episode(task=task, seed=int(fact.get("seed", i)), target=int(fact.get("target", -1)), instruction=instruction,
                       env_kwargs=fact.get("env_kwargs", {}), layout=fact.get("layout", {}),
                       actions=col("action", np.float32), states=states, obs=obs,
                       wrench={"right": stream[:, :half], "left": stream[:, half:]},
                       wrench_clean={"right": clean[:, :half], "left": clean[:, half:]},
                       wrench_time=np.arange(len(stream), dtype=np.float64) / rate, obs_wrench_index=index,
                       events=events, event_times={k: np.asarray(v, dtype=np.float64) for k, v in fact.get("event_times", {}).items()},
                       success=bool(fact.get("success", True)), failure_reason=fact.get("failure_reason"),
                       info={**fact.get("info", {}), "lerobot_episode_index": i})

    names = [f.get("demo") or f"demo_{i}" for i, f in enumerate(facts)]
    masks = _split_masks(ds.meta.info, names)
    root_attrs = dict(sidecar["root_attrs"]) if sidecar else {}
    root_attrs.update({"task": task, "control_freq": fps, "wrench_freq": rate,
                       "env_kwargs": root_attrs.get("env_kwargs", "{}"), "lerobot_source": str(root)})
    if overwrite and out.exists():
        out.unlink()
    write_episodes(out, (episode(i) for i in range(len(episodes))), root_attrs=root_attrs, names=names, masks=masks,
                   valid_fraction=valid_fraction)
    return {"out": str(out), "episodes": len(episodes), "frames": int(ds.meta.total_frames), "wrench_rate": rate,
            "splits": "LeRobot's" if masks else f"valid_fraction={valid_fraction}"}
