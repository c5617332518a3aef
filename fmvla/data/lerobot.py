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

import contextlib
import copy
import importlib.util
import json
import os
import shutil
import sys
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
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before huggingface_hub loads: a local root only, never the hub
    try:
        from ledataset.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise ImportError("LeRobot's dataset code (package lerobot-dataset 0.4.4, import name ledataset) is not in "
                          "this Python: `make lerobot-env` creates .venv-lerobot with it, and `fmvla export-lerobot`"
                          f" / `fmvla import-lerobot` run there ({e})") from e
    import datasets

    datasets.disable_progress_bars()
    return LeRobotDataset


# ----------------------------------------------------------------------------- wrench <-> frames


def _stream(arms: dict[str, np.ndarray]) -> np.ndarray:
    """{"right": (N, 6), "left": (N, 6)} -> (N, 12) in WRENCH_NAMES order."""
    return np.concatenate([arms["right"], arms["left"]], axis=1)


def wrench_windows(stream: np.ndarray, obs_index: np.ndarray, s: int, what: str = "wrench") -> tuple[np.ndarray, np.ndarray]:
    """A wrench stream (N, C) -> per frame (T, S, C) windows ending at each obs (frame 0: its one sample,
    repeated), and the samples after the last obs (n, C) that no frame holds. Needs obs t's sample at
    index t x S, the recorder's clock; `what` names the array in the error."""
    T = len(obs_index)
    expected = np.arange(T) * s
    if not np.array_equal(obs_index, expected):
        bad = int(np.flatnonzero(obs_index != expected)[0])
        raise DatasetError(f"{what}: obs {bad} has sample {obs_index[bad]}, expected {expected[bad]} "
                           f"({s} samples per frame from sample 0): a LeRobot frame holds a fixed window")
    padded = np.concatenate([np.repeat(stream[:1], s - 1, axis=0), stream[: (T - 1) * s + 1]])
    return padded.reshape(T, s, -1), stream[(T - 1) * s + 1:]


def stream_from_windows(frames: np.ndarray, tail: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `wrench_windows`: (T, S, C) windows [+ tail (n, C)] -> the stream (N, C) and each frame's
    newest sample index (T,)."""
    T, s = frames.shape[:2]
    parts = [frames[0, -1:], frames[1:].reshape(-1, frames.shape[2])]
    if tail is not None and len(tail):
        parts.append(tail)
    return np.concatenate(parts), np.arange(T, dtype=np.int64) * s


# ----------------------------------------------------------------------------- export


def _feature(dtype: str, shape, names=None) -> dict:
    return {"dtype": dtype, "shape": tuple(int(x) for x in shape), "names": list(names) if names is not None else None}


def _has_clean(ep: Episode) -> bool:
    return all(arm in ep.wrench_clean for arm in ("right", "left"))


def _features(ep: Episode, samples_per_frame: int, images: str) -> dict:
    obs = ep.obs
    feats = {
        "action": _feature("float32", (ACTION_DIM,), ACTION_NAMES),
        "observation.state": _feature("float32", (JOINT_STATE_DIM,), JOINT_STATE_NAMES),
        WRENCH_KEY: _feature("float32", (samples_per_frame, len(WRENCH_NAMES)), None),
        EFFORT_KEY: _feature("float32", (len(WRENCH_NAMES),), WRENCH_NAMES),
    }
    if _has_clean(ep):
        feats["sim.wrench_clean"] = _feature("float32", (samples_per_frame, len(WRENCH_NAMES)), None)
    if ep.states.shape[1]:  # robot data has no simulator state
        feats["sim.state"] = _feature("float64", (ep.states.shape[1],), None)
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


def _episode_windows(ep: Episode, s: int, where: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {"wrench": wrench_windows(_stream(ep.wrench), ep.obs_wrench_index, s, f"{where} 'wrench'")}
    if _has_clean(ep):
        out["wrench_clean"] = wrench_windows(_stream(ep.wrench_clean), ep.obs_wrench_index, s, f"{where} 'wrench_clean'")
    return out


def _frames(ep: Episode, feats: dict, windows: dict):
    wrench = windows["wrench"][0]
    for t in range(ep.num_steps):
        frame = {"action": ep.actions[t].astype(np.float32), "observation.state": ep.obs["joint_state"][t].astype(np.float32),
                 WRENCH_KEY: wrench[t].astype(np.float32), EFFORT_KEY: wrench[t, -1].astype(np.float32),
                 "task": ep.instruction}
        if "sim.wrench_clean" in feats:
            frame["sim.wrench_clean"] = windows["wrench_clean"][0][t].astype(np.float32)
        if "sim.state" in feats:
            frame["sim.state"] = ep.states[t].astype(np.float64)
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


def _episode_facts(name: str, ep: Episode, windows: dict) -> dict:
    facts = {"demo": name, "num_steps": ep.num_steps, "seed": ep.seed, "target": ep.target, "instruction": ep.instruction,
             "env_kwargs": ep.env_kwargs, "layout": ep.layout, "info": ep.info, "success": ep.success,
             "failure_reason": ep.failure_reason, "event_times": {k: v.tolist() for k, v in ep.event_times.items()},
             "wrench_tail": windows["wrench"][1].tolist()}
    if "wrench_clean" in windows:
        facts["wrench_clean_tail"] = windows["wrench_clean"][1].tolist()
    return facts


def _discard(ds, tmp: Path) -> None:
    """Drop a half-written export: LeRobot's metadata buffer would write its files again when `ds` is freed."""
    if ds is not None:
        ds.meta.metadata_buffer.clear()
        with contextlib.suppress(Exception):
            ds.finalize()
    shutil.rmtree(tmp, ignore_errors=True)


def _replace_folder(tmp: Path, out: Path) -> None:
    """Move the finished export to `out`; an old export there is set aside first and removed after."""
    old = None
    if out.exists():
        if not (out / "meta" / "info.json").is_file():
            raise FileExistsError(f"{out} exists and is not a LeRobot dataset folder (no meta/info.json): not replacing it")
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def export_lerobot(path, out, *, repo_id: str | None = None, images: str = "png", overwrite: bool = False,
                   progress: bool = True) -> dict:
    """Write the fmvla dataset at `path` as a LeRobot v3 dataset in the folder `out` (atomically: a
    failed or killed export leaves `out` as it was). Returns a summary."""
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
        names = demo_names(data)
        train = [n.decode() for n in f["mask/train"][()]] if "mask/train" in f else names
        valid = [n.decode() for n in f["mask/valid"][()]] if "mask/valid" in f else []
    # train, then valid, then demos in neither mask (in no LeRobot split; meta/fmvla.json keeps the masks)
    order = train + [n for n in valid if n not in train]
    order += [n for n in names if n not in order]
    tmp = temp_path_for(out)
    shutil.rmtree(tmp, ignore_errors=True)
    ds = None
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
            windows = _episode_windows(ep, s, f"{path}: {name}")
            for frame in _frames(ep, feats, windows):
                ds.add_frame(frame)
            ds.save_episode()
            facts.append(_episode_facts(name, ep, windows))
            if progress:
                print(f"\rexport {i + 1}/{len(order)} episodes", end="", flush=True, file=sys.stderr)
        ds.finalize()
        n_train, n_valid = len(train), len([n for n in valid if n not in train])
        ds.meta.info["splits"] = {"train": f"0:{n_train}", **({"valid": f"{n_train}:{n_train + n_valid}"} if n_valid else {})}
        write_info(ds.meta.info, tmp)
        root_attrs = {k: v for k, v in root.items() if k not in ("total", "num_demos", "created", "fmvla_version")}
        write_json_atomic(tmp / SIDECAR, {"format": SIDECAR_FORMAT, "source": str(path), "samples_per_frame": s,
                                          "root_attrs": root_attrs, "masks": {"train": train, "valid": valid},
                                          "episodes": facts})
        _replace_folder(tmp, out)
    except BaseException:
        _discard(ds, tmp)
        raise
    finally:
        if progress:
            print(file=sys.stderr)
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


VALID_SPLITS = ("valid", "val", "validation")  # the names LeRobot and HF datasets use for held-out episodes


def _split_masks(info_path: Path, info: dict, names: list[str]) -> dict[str, list[str]] | None:
    splits = info.get("splits") or {}
    held_out = next((k for k in VALID_SPLITS if k in splits), None)
    if held_out is None:
        return None
    out = {}
    for ours, theirs in (("train", "train"), ("valid", held_out)):
        text = str(splits.get(theirs, "0:0"))
        try:
            lo, hi = (int(x) for x in text.split(":"))
        except ValueError as e:
            raise DatasetError(f"{info_path}: splits.{theirs} = {text!r}, expected 'start:end' episode indices") from e
        out[ours] = names[lo:hi]
    return out


def _read_sidecar(root: Path, num_episodes: int) -> dict | None:
    path = root / SIDECAR
    if not path.is_file():
        return None
    try:
        sidecar = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable ({e})") from e
    if not isinstance(sidecar, dict) or sidecar.get("format") != SIDECAR_FORMAT:
        raise DatasetError(f"{path}: format {sidecar.get('format') if isinstance(sidecar, dict) else None!r}, "
                           f"expected {SIDECAR_FORMAT!r}")
    missing = [k for k in ("root_attrs", "episodes", "samples_per_frame") if k not in sidecar]
    if missing:
        raise DatasetError(f"{path}: missing {missing}")
    if len(sidecar["episodes"]) != num_episodes:
        raise DatasetError(f"{path}: {len(sidecar['episodes'])} episodes, but the dataset has {num_episodes}")
    return sidecar


def _wrench_of(batch: dict, feats: dict, where: str) -> tuple[np.ndarray, int]:
    """(T, S, 12) wrench windows of one episode's frames and S, from observation.wrench or observation.effort."""
    if WRENCH_KEY in feats:
        frames = np.asarray(batch[WRENCH_KEY], dtype=np.float32)
        if frames.ndim != 3 or frames.shape[2] != len(WRENCH_NAMES):
            raise DatasetError(f"{where}: '{WRENCH_KEY}' has shape {frames.shape[1:]} per frame, expected (S, {len(WRENCH_NAMES)})")
        return frames, frames.shape[1]
    if EFFORT_KEY in feats:
        vec = np.asarray(batch[EFFORT_KEY], dtype=np.float32)
        if vec.ndim != 2 or vec.shape[1] != len(WRENCH_NAMES):
            raise DatasetError(f"{where}: '{EFFORT_KEY}' has shape {vec.shape[1:]} per frame, expected ({len(WRENCH_NAMES)},): "
                               f"both wrists' F/T ({', '.join(WRENCH_NAMES[:3])}, ...)")
        return vec[:, None, :], 1
    raise DatasetError(f"{where}: no wrench: expected '{WRENCH_KEY}' (S, 12) per frame or '{EFFORT_KEY}' (12,)")


def _decode_video(path: Path, start_s: float, n: int, fps: float) -> np.ndarray:
    """n RGB frames (n, H, W, 3) uint8 of an mp4 from `start_s` on, by PyAV (LeRobot's own decoders need
    torchcodec with a system FFmpeg, or torchvision's VideoReader, which torchvision 0.29 no longer has)."""
    import av

    want = np.rint((start_s + np.arange(n) / fps) * fps).astype(np.int64)  # frame numbers on the file's clock
    frames = {}
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if start_s > 0:  # v3 packs many episodes in one file: start at the key frame before this one's
            container.seek(int(max(start_s - 1.0, 0.0) / stream.time_base), stream=stream, backward=True)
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
            out[cam] = np.stack([np.asarray(im.convert("RGB") if hasattr(im, "convert") else im, dtype=np.uint8)
                                 for im in batch[key]])
        else:
            start = float(ds.meta.episodes[i][f"videos/{key}/from_timestamp"])
            out[cam] = _decode_video(ds.root / ds.meta.get_video_file_path(i, key), start, n, float(ds.meta.fps))
    return out


def _open_lerobot(root: Path):
    LeRobotDataset = require_lerobot()
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{info_path}: unreadable ({e})") from e
    version = str(info.get("codebase_version"))
    if not version.startswith("v3."):
        raise DatasetError(f"{info_path}: codebase_version {version}, expected v3.x (LeRobot converts older datasets "
                           "with its convert_dataset_v21_to_v30 script)")
    for part in ("meta/tasks.parquet", "meta/episodes", "data"):
        if not (root / part).exists():
            raise DatasetError(f"{root}: no {part} (an incomplete LeRobot v3 dataset)")
    try:
        return LeRobotDataset(f"local/{root.name}", root=root), info_path
    except Exception as e:  # LeRobot raises bare Exceptions: say which folder
        raise DatasetError(f"{root}: LeRobot could not open it ({type(e).__name__}: {e})") from e


def import_lerobot(root, out, *, task: str | None = None, valid_fraction: float = 0.1, overwrite: bool = False) -> dict:
    """Write the LeRobot dataset in folder `root` as an fmvla HDF5 dataset at `out` (atomically); returns a
    summary. It needs `action` (14), `observation.state` (16) and a wrench (`observation.wrench` or
    `observation.effort`); an fmvla export reads back exactly (meta/fmvla.json restores what LeRobot has no key for)."""
    root, out = Path(root), Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    ds, info_path = _open_lerobot(root)
    feats, fps = ds.meta.features, float(ds.meta.fps)
    for key, width in (("action", ACTION_DIM), ("observation.state", JOINT_STATE_DIM)):
        if key not in feats:
            raise DatasetError(f"{root}: no '{key}' feature (fmvla needs {key} of {width} values a frame)")
        if tuple(feats[key]["shape"]) != (width,):
            raise DatasetError(f"{root}: '{key}' has shape {tuple(feats[key]['shape'])}, expected ({width},)")
    episodes = ds.meta.episodes
    sidecar = _read_sidecar(root, len(episodes))
    hf = ds.hf_dataset.with_format(None)
    task = task or (sidecar["root_attrs"]["task"] if sidecar else str(ds.meta.robot_type or "robot"))
    samples = _wrench_of(hf[0:1], feats, str(root))[1]
    if WRENCH_KEY not in feats:
        warnings.warn(f"{root}: '{EFFORT_KEY}' read as both wrists' F/T wrench ({', '.join(WRENCH_NAMES[:3])}, ...), one "
                      f"sample a frame: the wrench is stored at the frame rate ({fps:g} Hz), not fmvla's 100 Hz; the "
                      "history pipeline resamples it", stacklevel=2)
    rate = samples * fps
    task_text = {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    facts = sidecar["episodes"] if sidecar else [{} for _ in range(len(episodes))]

    def episode(i: int) -> Episode:
        lo, hi = int(episodes[i]["dataset_from_index"]), int(episodes[i]["dataset_to_index"])
        fact, batch, T = facts[i], hf[lo:hi], hi - lo
        where = f"{root}: episode {i}"
        if int(batch["episode_index"][0]) != int(episodes[i]["episode_index"]) or len(batch["action"]) != T:
            raise DatasetError(f"{where}: its frames {lo}:{hi} are not the episode's own")
        if fact and int(fact.get("num_steps", T)) != T:
            raise DatasetError(f"{root / SIDECAR}: episode {i} has {fact['num_steps']} steps there, {T} in the data")
        col = lambda key, dtype: np.asarray(batch[key], dtype=dtype)  # noqa: E731
        frames, s = _wrench_of(batch, feats, where)
        if s != samples:
            raise DatasetError(f"{where}: {s} wrench samples a frame, episode 0 has {samples}")
        tail = np.asarray(fact.get("wrench_tail", []), dtype=np.float32).reshape(-1, frames.shape[2])
        stream, index = stream_from_windows(frames, tail)
        clean = {}
        if "sim.wrench_clean" in feats:
            ctail = np.asarray(fact.get("wrench_clean_tail", []), dtype=np.float32).reshape(-1, frames.shape[2])
            clean_stream, _ = stream_from_windows(col("sim.wrench_clean", np.float32), ctail)
            clean = {"right": clean_stream[:, :6], "left": clean_stream[:, 6:]}
        # an fmvla export's clock is t / fps exactly; another dataset's own timestamps are kept
        time = np.arange(T, dtype=np.float64) / fps if sidecar else col("timestamp", np.float64)
        obs = {"joint_state": col("observation.state", np.float32), "time": time}
        if "observation.eef_pose" in feats:
            obs["eef_pose"] = col("observation.eef_pose", np.float32)
        if "observation.environment_state" in feats:
            obs["object_state"] = col("observation.environment_state", np.float32)
        obs.update(_images_of(ds, feats, i, T, batch))
        events = {k.removeprefix(EVENT_PREFIX): col(k, np.int32).reshape(T) for k in feats if k.startswith(EVENT_PREFIX)}
        states = col("sim.state", np.float64) if "sim.state" in feats else np.zeros((T, 0), dtype=np.float64)
        instruction = fact.get("instruction") or task_text[int(batch["task_index"][0])]
        return Episode(task=task, seed=int(fact.get("seed", i)), target=int(fact.get("target", -1)), instruction=instruction,
                       env_kwargs=fact.get("env_kwargs", {}), layout=fact.get("layout", {}),
                       actions=col("action", np.float32), states=states, obs=obs,
                       wrench={"right": stream[:, :6], "left": stream[:, 6:]}, wrench_clean=clean,
                       wrench_time=np.arange(len(stream), dtype=np.float64) / rate, obs_wrench_index=index,
                       events=events, event_times={k: np.asarray(v, dtype=np.float64) for k, v in fact.get("event_times", {}).items()},
                       success=bool(fact.get("success", True)), failure_reason=fact.get("failure_reason"),
                       info=fact.get("info", {}) if sidecar else {"lerobot_episode_index": i})

    names = [f.get("demo") or f"demo_{i}" for i, f in enumerate(facts)]
    masks = sidecar.get("masks") if sidecar else _split_masks(info_path, ds.meta.info, names)
    root_attrs = dict(sidecar["root_attrs"]) if sidecar else {"env_kwargs": "{}", "lerobot_source": str(root)}
    root_attrs.update({"task": task, "control_freq": fps, "wrench_freq": rate})
    write_episodes(out, (episode(i) for i in range(len(episodes))), root_attrs=root_attrs, names=names, masks=masks,
                   valid_fraction=valid_fraction)
    return {"out": str(out), "episodes": len(episodes), "frames": int(ds.meta.total_frames), "wrench_rate": rate,
            "splits": "meta/fmvla.json" if sidecar else ("LeRobot's" if masks else f"valid_fraction={valid_fraction}")}
