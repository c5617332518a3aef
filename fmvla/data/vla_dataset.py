"""Stage-2 training windows: one item per (demo, obs step t), carrying the context a memory variant needs.

Every item has the action chunk from obs t, the current state, the observation and metadata; the fields
of `WindowConfig.fields` add the variant's memory context (shapes at 20 Hz control, 30 Hz history rate,
C = 6 x number of arms):

    field           keys                                                   variants
    (always)        actions (H, 14), action_pad_mask (H,), state (16,),    all
                    object_state (D,) | images (V, 3, h, w), instruction,
                    task, demo, path, target, t, events_so_far {name: ()}
    force_history   force_history (L_t [+ pre-pad], C)                     fm_vae, force_only, gru, qformer
    state_history   state_history (L_t [+ pre-pad], 16)                    state_only
    state_window    state_window (taps, 16)                                fm_vae, gru, qformer, state_only
    ta_vla          wrench_window (taps, C), future_wrench (H, C)          ta_vla
    visual_history  object_state / images gain a leading K axis            pi_mem

Actions. The stored actions are OSC_POSE deltas relative to the current end-effector pose (+ the gripper
command), i.e. already pi0.5's "delta actions relative to the current state": with the default
`action_repr="delta"` nothing is subtracted here. `action_repr="chunk_relative"` expresses each step's
position command as the goal it set relative to the hand's position at the chunk's start, and
`"chunk_absolute"` as that goal in the world frame, `"chunk_dual"` as both (rows of 20;
fmvla.data.action_repr); goal chunks are normalised per chunk step (the statistics are (H, 14) or (H, 20)).
Past the episode end a chunk is padded with the hold action (zero motion, the last gripper command: what
the robot does once the task is over) and `action_pad_mask` is True on the real steps only.

Normalisation. Actions, state (and state windows), object_state and the histories are quantile-normalised
to [-1, 1] with statistics of the training split (`fit_vla_normalizers`); a checkpoint carries them as
`normalizers_state_dict`. For a frozen Stage-1 encoder pass that checkpoint's normaliser as "wrench" (or
"joint_history"), so the encoder sees exactly the frames it was trained on.

Histories. Each demo's stream is processed once at load (`process_stream`: causal resample to 30 Hz, then
causal EMA, as Stage 1 does) and sliced per item: the pipeline is causal, so the first `frames_at(...)`
frames of the whole processed stream equal processing the prefix that existed at obs t. Training adds
the random noise pre-pad; evaluation never does. The offset helpers (`tap_offsets`, `stride_offsets`,
`frames_at`, `window_indices`, `future_sample_indices`) are pure so the online policy reuses them as is.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, WeightedRandomSampler

from fmvla.data import store
from fmvla.data.action_repr import (
    check_action_repr,
    chunk_width,
    commanded_goals,
    goal_chunk_target,
    hand_positions,
    is_goal_repr,
)
from fmvla.data.history_dataset import pad_collate, read_stream, task_weights
from fmvla.data.wrench_pipeline import QuantileNormalizer, noise_prepad, process_stream
from fmvla.shapes import ACTION_DIM, ARMS, EEF_POSE_DIM

FIELDS = ("force_history", "state_history", "state_window", "ta_vla", "visual_history")
# a memory's long history (memory.long_history) -> the field that carries it (also its batch key)
LONG_HISTORY_FIELDS = {"force": "force_history", "joint_state": "state_history"}
LONG_HISTORY_NORMALIZERS = {"force": "wrench", "joint_state": "joint_history"}  # ... and its normaliser
LONG_HISTORY_STREAMS = {"force": "wrench", "joint_state": "joint_state"}  # ... and the raw stream (a VAE's)
OBS_MODES = ("lowdim", "rgb")
GRIPPER_DIMS = (6, 13)  # per arm [dx, dy, dz, drx, dry, drz, gripper], right arm first
VARIABLE_KEYS = ("force_history", "state_history")  # padded by vla_collate, with a <key>_mask
HISTORY_FIELDS = frozenset(VARIABLE_KEYS)  # the long histories: episode start (+ pre-pad) to now
SPLITS = ("train", "valid")

# normaliser name -> the _Demo array it is fitted on
NORM_SOURCES = {
    "state": "joint_state",
    "action": "actions",
    "wrench": "wrench",
    "joint_history": "joint_history",
    "object_state": "object_state",
}


# ----------------------------------------------------------------------------- config


@dataclass
class WindowConfig:
    """What an item holds. Times in seconds (paper values); frame counts follow from the file's rates."""

    fields: Sequence[str] = ("force_history", "state_window")  # FM-VLA; see the module docstring
    obs: str = "rgb"  # "rgb" (cams) or "lowdim" (obs/object_state + obs/eef_pose: lowdim_observation)
    lowdim_hand_relative: bool = False  # obs=lowdim: append each object's offset from each hand
    lowdim_near_mm: float | None = None  # hand_relative: also append tanh(offset / this), fine near the object
    lowdim_rotation: str = "quat"  # obs=lowdim: orientations as the env gives them, or "rot6d" (lowdim_observation)
    rot6d_scale: str = "unit"  # rot6d: its entries' normalising range, their bound [-1, 1] or "fitted" (_fit)
    cams: Sequence[str] = ("head", "right_wrist", "left_wrist")
    arms: Sequence[str] = ("right",)  # wrist F/T streams, concatenated channel-wise in this order
    action_horizon: int = 30  # H
    state_window_s: float = 0.9
    state_taps: int = 10
    wrench_window_s: float = 0.9  # TA-VLA's short window
    wrench_taps: int = 10
    visual_history_frames: int = 5  # pi-MEM's K (1 = the current frame only)
    visual_stride_s: float = 1.5
    history_rate: float = 30.0  # Hz of the processed histories
    ema_alpha: float = 0.3
    prepad_max_frames: int = 1000  # noise pre-pad length ~ U{0..max} frames at history_rate (~10 s)
    prepad_sigma: float = 0.05
    action_repr: str = "delta"  # or "chunk_relative" / "chunk_absolute" / "chunk_dual" (fmvla.data.action_repr)
    dual_hold_mm: float = 5.0  # chunk_dual: relative goals are executed when they move less than this
    # training only: the chance that an item whose action chunk ends before its demo's first event gets the
    # instruction of a target drawn uniformly from its task's (until the first event the expert acts the same
    # whatever the count asked for, so the chunk is right for any of them); 0: the demo's own, the paper's
    instruction_swap: float = 0.0

    def __post_init__(self):
        # Hydra hands over ListConfigs: normalise to plain immutable containers first.
        self.fields = frozenset(str(f) for f in self.fields)
        self.cams, self.arms = tuple(str(c) for c in self.cams), tuple(str(a) for a in self.arms)
        unknown = sorted(self.fields - set(FIELDS))
        if unknown:
            raise ValueError(f"WindowConfig.fields: unknown {unknown}; valid: {list(FIELDS)}")
        if self.obs not in OBS_MODES:
            raise ValueError(f"WindowConfig.obs must be one of {OBS_MODES}, got {self.obs!r}")
        if self.obs == "rgb" and not self.cams:
            raise ValueError("WindowConfig.cams: obs=rgb needs at least one camera")
        self.lowdim_hand_relative = bool(self.lowdim_hand_relative)
        self.lowdim_rotation = str(self.lowdim_rotation)
        if self.lowdim_rotation not in LOWDIM_ROTATIONS:
            raise ValueError(f"WindowConfig.lowdim_rotation must be one of {LOWDIM_ROTATIONS}, got {self.lowdim_rotation!r}")
        self.rot6d_scale = str(self.rot6d_scale)
        if self.rot6d_scale not in ROT6D_SCALES:
            raise ValueError(f"WindowConfig.rot6d_scale must be one of {ROT6D_SCALES}, got {self.rot6d_scale!r}")
        if self.rot6d_scale != "unit" and self.lowdim_rotation != "rot6d":
            raise ValueError(f"WindowConfig.rot6d_scale={self.rot6d_scale!r} scales 6D rotations, but "
                             f"lowdim_rotation={self.lowdim_rotation!r}")
        if self.lowdim_rotation != "quat" and self.obs != "lowdim":
            raise ValueError(f"WindowConfig.lowdim_rotation={self.lowdim_rotation!r} is an obs=lowdim feature, "
                             f"but obs={self.obs!r}")
        self.action_repr = check_action_repr(str(self.action_repr))
        self.dual_hold_mm = float(self.dual_hold_mm)
        if not (np.isfinite(self.dual_hold_mm) and self.dual_hold_mm >= 0):
            raise ValueError(f"WindowConfig.dual_hold_mm must be a finite distance >= 0 mm, got {self.dual_hold_mm}")
        if self.lowdim_hand_relative and self.obs != "lowdim":
            raise ValueError(f"WindowConfig.lowdim_hand_relative is an obs=lowdim feature, but obs={self.obs!r}")
        if self.lowdim_near_mm is not None:
            near = self.lowdim_near_mm
            near = float(near) if isinstance(near, (int, float)) and not isinstance(near, bool) else float("nan")
            if not (np.isfinite(near) and near > 0):
                raise ValueError(f"WindowConfig.lowdim_near_mm={self.lowdim_near_mm!r}: expected null or a distance > 0 mm")
            if not self.lowdim_hand_relative:
                raise ValueError("WindowConfig.lowdim_near_mm scales the hand-relative offsets: it needs "
                                 "lowdim_hand_relative=true (obs.hand_relative=true)")
            self.lowdim_near_mm = near
        self.instruction_swap = float(self.instruction_swap)
        if not 0.0 <= self.instruction_swap <= 1.0:
            raise ValueError(f"WindowConfig.instruction_swap (data.instruction_swap) is a probability in [0, 1], "
                             f"got {self.instruction_swap}")
        if not self.arms or set(self.arms) - set(ARMS):
            raise ValueError(f"WindowConfig.arms must be a non-empty subset of {ARMS}, got {self.arms}")
        for name in ("action_horizon", "state_taps", "wrench_taps", "visual_history_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"WindowConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def needs_wrench(self) -> bool:
        return bool(self.fields & {"force_history", "ta_vla"})

    @property
    def needs_joint_history(self) -> bool:
        return "state_history" in self.fields

    def normalizer_keys(self) -> list[str]:
        keys = ["state", "action"]
        keys += ["wrench"] * self.needs_wrench + ["joint_history"] * self.needs_joint_history
        return keys + ["object_state"] * (self.obs == "lowdim")


# ----------------------------------------------------------------------------- pure window maths


def tap_offsets(window_s: float, taps: int, rate: float) -> np.ndarray:
    """`taps` step offsets spaced evenly over the last window_s seconds, oldest first, ending at 0.

    0.9 s, 10 taps: at 20 Hz -18, -16, ..., 0 (stride 2); at 30 Hz -27, -24, ..., 0 (stride 3)."""
    if taps < 1:
        raise ValueError(f"taps must be >= 1, got {taps}")
    steps_back = np.arange(taps - 1, -1, -1) / max(taps - 1, 1)  # 1 .. 0; a single tap is the current step
    return np.round(-window_s * rate * steps_back).astype(np.int64)


def stride_offsets(count: int, stride_s: float, rate: float) -> np.ndarray:
    """`count` offsets stride_s apart ending at 0: pi-MEM's 5 frames at 1.5 s, 20 Hz -> -120, -90, ..., 0."""
    stride = int(round(stride_s * rate))
    return -stride * np.arange(count - 1, -1, -1, dtype=np.int64)


def frames_at(sample_index, in_rate: float, out_rate: float):
    """How many out_rate frames exist once input sample `sample_index` (0-based) is in: resample_causal's
    floor((N - 1) * out / in) + 1 for N = sample_index + 1. Works on ints and integer arrays."""
    n = np.floor(np.asarray(sample_index) * out_rate / in_rate + 1e-9).astype(np.int64) + 1
    return int(n) if n.ndim == 0 else n


def window_indices(current: int, offsets: np.ndarray, length: int) -> np.ndarray:
    """current + offsets, clamped to [0, length): the start repeats the first frame, the end the last."""
    return np.clip(current + np.asarray(offsets), 0, length - 1)


def chunk_indices(t: int, horizon: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Steps t .. t + H - 1 clamped to the episode, and a mask that is True on steps that exist."""
    steps = t + np.arange(horizon)
    return np.minimum(steps, length - 1), steps < length


def future_sample_indices(obs_index: np.ndarray, t: int, horizon: int, num_samples: int,
                          samples_per_step: int) -> np.ndarray:
    """Newest wrench sample at obs t + h + 1 (after action t + h acted), h = 0..H-1.

    Past the last obs the step grid is extended (the stream holds the samples after the final action),
    then clamped to the last sample: the episode end repeats the final wrench."""
    steps = t + 1 + np.arange(horizon)
    last = len(obs_index) - 1
    extended = obs_index[last] + (steps - last) * samples_per_step
    idx = np.where(steps <= last, obs_index[np.minimum(steps, last)], extended)
    return np.minimum(idx, num_samples - 1)


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (..., h, w, 3) camera frames -> float (..., 3, h, w) in [-1, 1] (the vision tower's input)."""
    x = torch.from_numpy(np.ascontiguousarray(images))
    return x.movedim(-1, -3).float().div_(127.5).sub_(1.0)


def first_event_step(events: dict[str, np.ndarray], length: int) -> int:
    """The first obs step at which any of a demo's event counts (per step, so far) is above 0; `length` if none."""
    steps = [int(np.argmax(v > 0)) for v in events.values() if (np.asarray(v) > 0).any()]
    return min(steps, default=length)


def hold_action(last_action: np.ndarray) -> np.ndarray:
    """The chunk pad past the episode end: zero OSC motion, the last gripper command of each arm."""
    hold = np.zeros_like(last_action)
    hold[list(GRIPPER_DIMS)] = last_action[list(GRIPPER_DIMS)]
    return hold


# ----------------------------------------------------------------------------- loading


@dataclass
class _Demo:
    path: str
    name: str
    task: str
    instruction: str
    target: int
    control_rate: float
    wrench_rate: float
    actions: np.ndarray  # (T, 14)
    joint_state: np.ndarray  # (T, 16)
    obs_index: np.ndarray  # (T,) newest wrench sample at each obs
    num_wrench: int  # N raw samples
    events: dict[str, np.ndarray]  # (T,) cumulative counts
    object_state: np.ndarray | None = None  # (T, D)
    wrench: np.ndarray | None = None  # (M, C) processed 30 Hz frames of cfg.arms
    joint_history: np.ndarray | None = None  # (M', 16) processed 30 Hz joint_state
    hold: np.ndarray | None = None  # (14,) normalised hold action, set by _normalise (raw for goal chunks)
    hand_pos: np.ndarray | None = None  # (T, 2, 3) both hands' positions at each obs (goal chunks)
    goals: np.ndarray | None = None  # (T, 2, 3) the position goal each step commanded (goal chunks)

    @property
    def T(self) -> int:
        return len(self.actions)


def _check_cameras(path: str, summary: dict, demo: str, cams: Sequence[str]) -> None:
    have = summary["cameras"]
    missing = [c for c in cams if c not in have]
    if missing:
        raise store.DatasetError(
            f"{path}: {demo} has no 'obs/{missing[0]}_rgb' (obs=rgb needs cameras {list(cams)}, the file has "
            f"{have or 'none'}): it was generated with render=false; `fmvla rerender {path} --out <new.hdf5>` "
            f"adds the images, or use obs=lowdim")


LOWDIM_KEYS = ("object_state", "eef_pose")
OBJECT_BLOCK = 7  # every task's visible object state is [pos(3), quat wxyz(4)] per object
HAND_POS_SLICES = (slice(0, 3), slice(7, 10))  # eef_pose = [right pos, quat xyzw, left pos, quat xyzw]
# "quat": the env's quaternions; "rot6d": the first two columns of each rotation matrix, continuous and unique
LOWDIM_ROTATIONS = ("quat", "rot6d")
ROT6D_SCALES = ("unit", "fitted")


def hand_relative_positions(object_state, eef_pose) -> np.ndarray:
    """Each object's position minus each hand's, (..., 6 x objects): [obj0 - right, obj0 - left, obj1 - right, ...].

    What a wrist camera shows directly, and what a reach must drive to zero; from absolute poses alone a
    small policy has to learn that subtraction from demos first."""
    object_state, eef_pose = np.asarray(object_state, dtype=np.float64), np.asarray(eef_pose, dtype=np.float64)
    _check_blocks(object_state, eef_pose)
    objects = object_state.reshape(*object_state.shape[:-1], -1, OBJECT_BLOCK)[..., :3]  # (..., n, 3)
    hands = np.stack([eef_pose[..., s] for s in HAND_POS_SLICES], axis=-2)  # (..., 2, 3)
    rel = objects[..., :, None, :] - hands[..., None, :, :]  # (..., n, 2, 3)
    return rel.reshape(*rel.shape[:-3], -1)


def _check_blocks(object_state: np.ndarray, eef_pose: np.ndarray) -> None:
    if object_state.shape[-1] % OBJECT_BLOCK:
        raise ValueError(f"object_state has {object_state.shape[-1]} values per step, not a multiple of "
                         f"{OBJECT_BLOCK} ([pos(3), quat(4)] per object)")
    if eef_pose.shape[-1] != EEF_POSE_DIM:
        raise ValueError(f"eef_pose has {eef_pose.shape[-1]} values per step, expected {EEF_POSE_DIM} (both hands' pos + quat)")


def rotation_6d(quat, order: str) -> np.ndarray:
    """(..., 4) quaternions ("wxyz" or "xyzw") -> (..., 6): the first two columns of their rotation matrices.

    q and -q are one rotation, and the env's quaternions take either sign: robosuite's hand quaternions
    keep w >= 0, and a gripper pointing down has w near 0, so they flip sign many times an episode. The
    two columns are the same for both (Zhou et al. 2019: continuous, unlike any 4-number form). A zero
    quaternion (cups' block while a cup hides it) stays zeros."""
    q = np.asarray(quat, dtype=np.float64)
    if order == "xyzw":
        q = q[..., [3, 0, 1, 2]]
    elif order != "wxyz":
        raise ValueError(f"rotation_6d: order must be 'wxyz' or 'xyzw', got {order!r}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(np.divide(q, norm, out=np.zeros_like(q), where=norm > 0), -1, 0)
    col0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)
    col1 = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=-1)
    r6 = np.concatenate([col0, col1], axis=-1)
    return np.where(norm > 0, r6, 0.0)


def _poses_6d(poses: np.ndarray, order: str) -> np.ndarray:
    """(..., 7 n) [pos(3), quat(4)] blocks -> (..., 9 n) [pos(3), rotation_6d(6)] blocks."""
    blocks = poses.reshape(*poses.shape[:-1], -1, 7)
    out = np.concatenate([blocks[..., :3], rotation_6d(blocks[..., 3:], order)], axis=-1)
    return out.reshape(*poses.shape[:-1], -1)


def lowdim_observation(obs, hand_relative: bool = False, rotation: str = "quat",
                       near_mm: float | None = None) -> np.ndarray:
    """obs=lowdim's observation vector: the visible object state and both end-effector poses, (..., D).

    The hand poses stand in for what the wrist cameras show (where the object is relative to each hand);
    without them a policy must learn the arm's forward kinematics from joint angles first. With
    `rotation="rot6d"` every orientation is given as `rotation_6d` (D grows by 2 per pose); with
    `hand_relative` each object's offset from each hand is appended (`hand_relative_positions`); with
    `near_mm` as well, tanh(offset / near_mm) of each: offsets are normalised over every frame, where a
    carried object spans tens of cm, so the few cm a grasp needs are a small part of that range; these stay
    of order one within ~near_mm of the object and saturate far from it. `obs` is an env observation or a
    demo's `obs` group (arrays with a leading time axis)."""
    if rotation not in LOWDIM_ROTATIONS:
        raise ValueError(f"lowdim rotation must be one of {LOWDIM_ROTATIONS}, got {rotation!r}")
    objects, hands = (np.asarray(obs[k], dtype=np.float64) for k in LOWDIM_KEYS)
    parts = [objects, hands]
    if rotation == "rot6d":
        _check_blocks(objects, hands)
        parts = [_poses_6d(objects, "wxyz"), _poses_6d(hands, "xyzw")]
    if hand_relative:
        parts.append(hand_relative_positions(objects, hands))
        if near_mm is not None:
            parts.append(np.tanh(parts[-1] / (float(near_mm) / 1000.0)))
    elif near_mm is not None:
        raise ValueError("lowdim_observation: near_mm scales the hand-relative offsets, so it needs hand_relative")
    return np.concatenate(parts, axis=-1)


def _object_state(f: h5py.File, path: str, demo: str, cfg: WindowConfig) -> np.ndarray:
    g = f["data"][demo]
    for key in LOWDIM_KEYS:
        if f"obs/{key}" not in g:
            raise store.DatasetError(f"{path}: {demo} has no 'obs/{key}' (needed by obs=lowdim)")
    arrays = {}
    for k in LOWDIM_KEYS:
        x = g[f"obs/{k}"][()].astype(np.float64)
        store.check_finite(Path(path), demo, f"obs/{k}", x)  # the store's message: key + sample index
        arrays[k] = x.reshape(len(x), -1)  # one flat vector per step
    try:
        return lowdim_observation(arrays, cfg.lowdim_hand_relative, cfg.lowdim_rotation, cfg.lowdim_near_mm)
    except ValueError as e:
        raise store.DatasetError(f"{path}: {demo}: {e}") from None


def _wrench_frames(f: h5py.File, path: str, demo: str, cfg: WindowConfig) -> np.ndarray:
    streams = [process_stream(*read_stream(f, path, demo, "wrench", arm), cfg.history_rate, cfg.ema_alpha)
               for arm in cfg.arms]
    return np.concatenate(streams, axis=1)


def _load_demo(f: h5py.File, path: str, demo: str, cfg: WindowConfig, *, wrench: bool, joint_history: bool,
               object_state: bool) -> _Demo:
    g, attrs = f["data"][demo], f["data"].attrs
    actions = g["actions"][()].astype(np.float64)
    if actions.shape[1] != ACTION_DIM:
        raise store.DatasetError(f"{path}: {demo} 'actions' has shape {actions.shape}, expected (T, {ACTION_DIM})")
    joint_state, control_rate = read_stream(f, path, demo, "joint_state", "right")  # checks NaN/inf per sample
    d = _Demo(path=path, name=demo, task=str(attrs["task"]), instruction=str(g.attrs["instruction"]),
              target=int(g.attrs["target"]), control_rate=control_rate, wrench_rate=float(attrs["wrench_freq"]),
              actions=actions, joint_state=joint_state, obs_index=g["wrench/obs_index"][()].astype(np.int64),
              num_wrench=int(g["wrench/right"].shape[0]),
              events={k: g["events"][k][()].astype(np.int64) for k in g.get("events", {})})
    if wrench:
        d.wrench = _wrench_frames(f, path, demo, cfg)
    if joint_history:
        d.joint_history = process_stream(joint_state, control_rate, cfg.history_rate, cfg.ema_alpha)
    if object_state:
        d.object_state = _object_state(f, path, demo, cfg)
    if is_goal_repr(cfg.action_repr):
        if "obs/eef_pose" not in g:
            raise store.DatasetError(f"{path}: {demo} has no 'obs/eef_pose' (needed by action_repr={cfg.action_repr})")
        d.hand_pos = hand_positions(g["obs/eef_pose"][()])
        d.goals = commanded_goals(actions, d.hand_pos)
    return d


def goal_chunk(d: _Demo, t: int, horizon: int, action_repr: str) -> np.ndarray:
    """The raw goal chunk (H, chunk_width) from obs t (a goal representation): padded past the end with the
    hold action, whose goal is the last commanded one (the hand stays where the demo left it)."""
    idx, real = chunk_indices(t, horizon, d.T)
    actions = np.where(real[:, None], d.actions[idx], hold_action(d.actions[-1]))
    return goal_chunk_target(action_repr, actions, d.goals[idx], d.hand_pos[t])


def _load_file(path, split: str, cfg: WindowConfig, *, check_cams: bool, **needs) -> tuple[list[_Demo], dict]:
    path = str(path)
    summary = store.validate_dataset(path)  # missing keys, shapes, non-finite wrench/actions, bad indices
    with h5py.File(path, "r") as f:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f[f"mask/{split}"][()]]
        if check_cams and names:
            _check_cameras(path, summary, names[0], cfg.cams)  # the store checked all demos share obs keys
        return [_load_demo(f, path, name, cfg, **needs) for name in names], summary


def _check_same_shapes(summaries: dict[str, dict], cfg: WindowConfig) -> None:
    # Items of different files are stacked in one batch: per-step shapes must agree across files.
    keys = [f"{c}_rgb" for c in cfg.cams] if cfg.obs == "rgb" else ["object_state"]
    first_path, first = next(iter(summaries.items()))
    for path, summary in summaries.items():
        for key in keys:
            if summary["obs"].get(key) != first["obs"].get(key):
                raise store.DatasetError(f"{path}: 'obs/{key}' has per-step shape {summary['obs'].get(key)}, "
                                         f"but {first_path} has {first['obs'].get(key)}: they cannot share a batch")


def _load(paths, split: str, cfg: WindowConfig, *, everything: bool) -> list[_Demo]:
    """Demos of `split` of every file; everything=True loads every stream (to fit normalisers)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ValueError("no dataset files given")
    needs = {"wrench": everything or cfg.needs_wrench, "joint_history": everything or cfg.needs_joint_history,
             "object_state": cfg.obs == "lowdim"}
    demos, summaries = [], {}
    for path in paths:
        file_demos, summaries[str(path)] = _load_file(path, split, cfg, check_cams=not everything and cfg.obs == "rgb",
                                                      **needs)
        demos += file_demos
    if not demos:
        raise ValueError(f"no '{split}' demos in {[str(p) for p in paths]}")
    _check_same_shapes(summaries, cfg)
    return demos


# ----------------------------------------------------------------------------- normalisers


GOAL_FIT_STRIDE = 3  # obs steps between the chunks the goal-chunk statistics are fitted on


def _fit(demos: list[_Demo], keys: Sequence[str], cfg: WindowConfig) -> dict[str, QuantileNormalizer]:
    out = {}
    for k in keys:
        if k == "action" and is_goal_repr(cfg.action_repr):  # per chunk step: (H, chunk_width) statistics
            chunks = [goal_chunk(d, t, cfg.action_horizon, cfg.action_repr).astype(np.float32) for d in demos
                      for t in range(0, d.T, GOAL_FIT_STRIDE)]
            out[k] = QuantileNormalizer.fit(np.stack(chunks))
        else:
            out[k] = QuantileNormalizer.fit(np.concatenate([getattr(d, NORM_SOURCES[k]) for d in demos]))
    if "object_state" in out and cfg.lowdim_rotation == "rot6d":
        channels = rot6d_channels(len(out["object_state"].q01), cfg)
        scale = _unit_range if cfg.rot6d_scale == "unit" else _floored_range
        out["object_state"] = scale(out["object_state"], channels)
    return out


def rot6d_channels(width: int, cfg: WindowConfig) -> np.ndarray:
    """Indices of the 6D-rotation values in a rot6d lowdim vector of `width`: [pos(3), rot(6)] per object,
    then per hand, then (hand_relative) 6 offsets per object, then (lowdim_near_mm) their 6 near-field values."""
    per_object = 9 + (6 if cfg.lowdim_hand_relative else 0) + (6 if cfg.lowdim_near_mm is not None else 0)
    objects, rest = divmod(width - 18, per_object)
    if rest or objects < 0:
        raise ValueError(f"a rot6d lowdim vector of {width} values does not split into objects and two hands")
    blocks = np.arange(objects + 2)[:, None] * 9 + np.arange(3, 9)[None, :]
    return blocks.reshape(-1)


def _unit_range(norm: QuantileNormalizer, channels: np.ndarray) -> QuantileNormalizer:
    """The normaliser with [-1, 1] as the range of `channels`: rotation-matrix entries are bounded by 1,
    and fitted quantiles of a near-constant one (an upright cup) would blow a 2-degree tilt up to ~50."""
    q01, q99 = np.array(norm.q01, dtype=np.float64), np.array(norm.q99, dtype=np.float64)
    q01[channels], q99[channels] = -1.0, 1.0
    return QuantileNormalizer(q01, q99)


ROT6D_MIN_RANGE = 0.05  # rot6d_scale=fitted: ~3 degrees of tilt spans at most the whole [-1, 1]


def _floored_range(norm: QuantileNormalizer, channels: np.ndarray) -> QuantileNormalizer:
    """The fitted 1-99% range of `channels`, widened to at least ROT6D_MIN_RANGE about its centre: a small
    rotation keeps the weight its fitted range gives it, and a near-constant entry is not blown up."""
    q01, q99 = np.array(norm.q01, dtype=np.float64), np.array(norm.q99, dtype=np.float64)
    centre, half = (q01 + q99) / 2, np.maximum(q99 - q01, ROT6D_MIN_RANGE) / 2
    q01[channels], q99[channels] = (centre - half)[channels], (centre + half)[channels]
    return QuantileNormalizer(q01, q99)


def fit_vla_normalizers(paths, cfg: WindowConfig | None = None) -> dict[str, QuantileNormalizer]:
    """Quantile stats of the training split: state (16), action (14), wrench (6 x arms, processed 30 Hz
    frames; equal to Stage 1's fit_normalizer for arms=[right]), joint_history (16), + object_state for
    obs=lowdim."""
    cfg = cfg or WindowConfig()
    keys = ["state", "action", "wrench", "joint_history"] + ["object_state"] * (cfg.obs == "lowdim")
    return _fit(_load(paths, "train", cfg, everything=True), keys, cfg)


def normalizers_state_dict(normalizers: dict[str, QuantileNormalizer]) -> dict[str, dict]:
    return {k: n.state_dict() for k, n in normalizers.items()}


def normalizers_from_state_dict(state: dict[str, dict]) -> dict[str, QuantileNormalizer]:
    return {k: QuantileNormalizer.from_state_dict(s) for k, s in state.items()}


def denormalize_actions(actions, normalizers):
    """Model-space actions (..., 14) -> env actions; numpy in, numpy out; torch in, torch out (same device)."""
    norm = normalizers["action"] if isinstance(normalizers, dict) else normalizers
    if isinstance(actions, torch.Tensor):
        raw = norm.denormalize(actions.detach().cpu().double().numpy())
        return torch.as_tensor(raw, dtype=actions.dtype, device=actions.device)
    return norm.denormalize(actions)


def _normalise(d: _Demo, norms: dict[str, QuantileNormalizer], cfg: WindowConfig) -> _Demo:
    """A copy of the demo with every array the model sees normalised (float32), done once at load
    (goal chunks are built per item, so they are normalised per item)."""
    out = {}
    goals = is_goal_repr(cfg.action_repr)
    want = (cfg.action_horizon, chunk_width(cfg.action_repr))
    if goals and np.asarray(norms["action"].q01).shape != want:
        raise ValueError(f"action_repr={cfg.action_repr} needs per-step action statistics of shape {want}, got "
                         f"{np.asarray(norms['action'].q01).shape} (another representation's or horizon's?)")
    for key, attr in NORM_SOURCES.items():
        x = getattr(d, attr)
        if x is None or (goals and key == "action"):
            continue
        q = np.asarray(norms[key].q01)
        if q.shape != x.shape[1:]:
            raise ValueError(f"normalizer '{key}' has {q.shape} channels, {d.path}: {d.name} '{attr}' has "
                             f"{x.shape[1:]} (e.g. a 1-arm Stage-1 wrench normaliser with two arms)")
        out[attr] = norms[key].normalize(x).astype(np.float32)
    if not goals:
        out["hold"] = norms["action"].normalize(hold_action(d.actions[-1])).astype(np.float32)
    return dataclasses.replace(d, **out)


# ----------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class EventSampling:
    """Draw training windows near memory events more often: the obs steps from `before_s` before an event
    (a chunk starting there already holds what follows it) to `after_s` after it, where what to do next
    depends on how many events came before, weigh `weight` times the others."""

    weight: float = 1.0
    before_s: float = 1.5
    after_s: float = 3.0

    def __post_init__(self):
        if not self.weight >= 1.0:
            raise ValueError(f"data.near_event_weight must be >= 1 (1: uniform), got {self.weight}")
        if self.before_s < 0 or self.after_s < 0:
            raise ValueError(f"data.near_event_window_s must be two seconds >= 0 (before, after), "
                             f"got {[self.before_s, self.after_s]}")

    def mask(self, d: _Demo) -> np.ndarray:
        """(T,) True at the obs steps of demo d within the window of any of its events."""
        near = np.zeros(d.T, bool)
        before, after = int(round(self.before_s * d.control_rate)), int(round(self.after_s * d.control_rate))
        for counts in d.events.values():
            for step in np.flatnonzero(np.diff(counts) > 0) + 1:
                near[max(step - before, 0): step + after + 1] = True
        return near


def _t(x, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)


class VLAWindowDataset(Dataset):
    """Every obs step of every demo of `split` of every file; items as in the module docstring."""

    def __init__(self, paths, split: str = "train", cfg: WindowConfig | None = None,
                 normalizers: dict[str, QuantileNormalizer] | None = None, train: bool | None = None, seed: int = 0):
        self.cfg = cfg or WindowConfig()
        self.train = split == "train" if train is None else bool(train)
        self.seed = seed
        raw = _load(paths, split, self.cfg, everything=False)
        self.normalizers = self._normalizers(paths, split, raw, normalizers)
        self.demos = [_normalise(d, self.normalizers, self.cfg) for d in raw]
        self._ends = np.cumsum([d.T for d in self.demos])
        self._instructions = {task: sorted({d.instruction for d in self.demos if d.task == task})
                              for task in {d.task for d in self.demos}}
        self._first_event = [first_event_step(d.events, d.T) for d in self.demos]
        self._handles: dict[str, h5py.File] = {}
        self._handles_pid = os.getpid()
        self._draws = self._swaps = 0

    def _normalizers(self, paths, split, raw, given) -> dict[str, QuantileNormalizer]:
        keys = self.cfg.normalizer_keys()
        if given is None:  # the training split's stats, never the split being served
            return _fit(raw, keys, self.cfg) if split == "train" else fit_vla_normalizers(paths, self.cfg)
        missing = [k for k in keys if k not in given]
        if missing:
            raise ValueError(f"normalizers lack {missing}, needed by fields {sorted(self.cfg.fields)} and "
                             f"obs={self.cfg.obs}; fit them with fit_vla_normalizers")
        return {k: given[k] for k in keys}

    def __len__(self) -> int:
        return int(self._ends[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Item index -> (demo index, obs step t)."""
        if not 0 <= i < len(self):
            raise IndexError(f"item {i} out of range [0, {len(self)})")
        d = int(np.searchsorted(self._ends, i, side="right"))
        return d, int(i - (self._ends[d - 1] if d else 0))

    def sampling_weights(self, near_event: EventSampling | None = None) -> torch.Tensor:
        """Per-item task-balanced weights (Stage 1's inverse-frequency sampling, over items); with
        `near_event`, the items near one of the demo's memory events weigh `near_event.weight` times more."""
        weights = task_weights([d.task for d in self.demos for _ in range(d.T)])
        if near_event is None or near_event.weight == 1.0:
            return weights
        near = np.concatenate([near_event.mask(d) for d in self.demos])
        if not near.any():
            files = sorted({d.path for d in self.demos})
            raise ValueError(f"data.near_event_weight={near_event.weight}: no demo of {files} records an event "
                             f"(events/<name> in the file), so there is nothing to sample near")
        return weights * torch.from_numpy(np.where(near, near_event.weight, 1.0))

    def sampler(self, num_samples: int, seed: int = 0, near_event: EventSampling | None = None) -> WeightedRandomSampler:
        return WeightedRandomSampler(self.sampling_weights(near_event), num_samples, replacement=True,
                                     generator=torch.Generator().manual_seed(seed))

    def history_group_batches(self, batch_size: int, items_per_history: int, num_batches: int, seed: int = 0,
                              near_event: EventSampling | None = None) -> HistoryGroupBatchSampler:
        """Training batches of `batch_size // items_per_history` groups, each `items_per_history` items of one
        demo under one shared pre-pad draw, so each item's long history is a prefix of its group's longest."""
        return HistoryGroupBatchSampler(self.sampling_weights(near_event), self._ends, batch_size,
                                        items_per_history, num_batches, seed)

    def __getitem__(self, i) -> dict:
        if isinstance(i, tuple):  # (item, history group) from HistoryGroupBatchSampler
            return self.item(*i)
        return self.item(i)

    def item(self, i: int, history_group: int | None = None, without: frozenset = frozenset()) -> dict:
        """Item i, leaving out the fields in `without` (a long history whose encoding is cached elsewhere).
        Items given the same `history_group` (training only) share one pre-pad draw and carry the group's id
        as `history_group`: items of one demo then hold prefixes of one history."""
        d_idx, t = self.locate(i)
        demo = self.demos[d_idx]
        item = self._base(demo, t)
        item.update(self._obs(demo, t))
        if history_group is None:
            rng = self._rng(i)
        else:
            if not self.train:
                raise ValueError("history groups share a training pre-pad: this dataset is not a training one")
            rng = self._group_rng(history_group)
            item["history_group"] = torch.tensor(history_group)
        fields = self.cfg.fields - without
        if "state_window" in fields:
            item["state_window"] = self._state_window(demo, t)
        for field in (f for f in VARIABLE_KEYS if f in fields):  # a fixed order: the pre-pad draws reproduce
            stream, counts = self._history_source(demo, field)
            item[field] = self._prepad(stream[: counts[t]], rng)
        if "ta_vla" in fields:
            item.update(self._ta_vla(demo, t))
        if self.train and self.cfg.instruction_swap > 0 and t + self.cfg.action_horizon <= self._first_event[d_idx]:
            item["instruction"] = self._swapped_instruction(demo, i)
        return item

    def _swapped_instruction(self, d: _Demo, i: int) -> str:
        choices = self._instructions[d.task]
        # its own stream (the spawn key), so the pre-pads drawn with or without swapping stay the same; the
        # counter varies repeated reads of one item
        self._swaps += 1
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, torch.initial_seed(), i, self._swaps],
                                                           spawn_key=(2,)))
        if len(choices) < 2 or rng.random() >= self.cfg.instruction_swap:
            return d.instruction
        return choices[int(rng.integers(len(choices)))]

    def history_prefixes(self, d_idx: int, field: str, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """Demo d_idx's whole long history `field`, pre-padded once with rng (None: no pre-pad, as in
        evaluation), and how many of its frames the item of each obs step holds: -> (frames (L, C), lengths (T,)).
        frames[:lengths[t]] is item t's history under that one pre-pad draw."""
        if field not in HISTORY_FIELDS:
            raise ValueError(f"history_prefixes: {field!r} is not one of {sorted(HISTORY_FIELDS)}")
        stream, counts = self._history_source(self.demos[d_idx], field)
        whole = stream[: counts[-1]]
        padded = self._prepad(whole, rng).numpy()
        return padded, counts + (len(padded) - len(whole))

    # ------------------------------------------------------------------ parts of an item

    def _rng(self, i: int) -> np.random.Generator | None:
        if not self.train:
            return None
        # torch.initial_seed() differs per DataLoader worker and epoch: copies of this dataset in workers
        # must not replay the same pre-pads. The draw counter varies repeated reads of one item.
        self._draws += 1
        return np.random.default_rng([self.seed, torch.initial_seed(), i, self._draws])

    def _group_rng(self, group: int) -> np.random.Generator:
        # the same for every item of a group, and apart from every item's own stream (_rng) by its spawn key
        return np.random.default_rng(np.random.SeedSequence([self.seed, torch.initial_seed(), group], spawn_key=(1,)))

    def _base(self, d: _Demo, t: int) -> dict:
        idx, real = chunk_indices(t, self.cfg.action_horizon, d.T)
        if is_goal_repr(self.cfg.action_repr):
            actions = self.normalizers["action"].normalize(goal_chunk(d, t, self.cfg.action_horizon,
                                                                       self.cfg.action_repr))
        else:
            actions = np.where(real[:, None], d.actions[idx], d.hold)
        return {
            "actions": _t(actions),
            "action_pad_mask": torch.from_numpy(real),
            "state": _t(d.joint_state[t]),
            "instruction": d.instruction,
            "task": d.task,
            "demo": d.name,
            "path": d.path,
            "target": torch.tensor(d.target),
            "t": torch.tensor(t),
            "events_so_far": {k: torch.tensor(int(v[t])) for k, v in d.events.items()},
        }

    def _obs(self, d: _Demo, t: int) -> dict:
        history = "visual_history" in self.cfg.fields
        offsets = stride_offsets(self.cfg.visual_history_frames, self.cfg.visual_stride_s, d.control_rate)
        idx = window_indices(t, offsets, d.T) if history else np.array([t])
        if self.cfg.obs == "lowdim":
            x = d.object_state[idx]
            return {"object_state": _t(x if history else x[0])}
        images = self._images(d, idx)
        return {"images": images if history else images[0]}

    def _state_window(self, d: _Demo, t: int) -> torch.Tensor:
        offsets = tap_offsets(self.cfg.state_window_s, self.cfg.state_taps, d.control_rate)
        return _t(d.joint_state[window_indices(t, offsets, d.T)])

    def _prepad(self, x: np.ndarray, rng: np.random.Generator | None) -> torch.Tensor:
        if rng is not None and self.cfg.prepad_max_frames > 0:  # training only: the paper disables it at eval
            x = noise_prepad(x, rng, self.cfg.prepad_max_frames, self.cfg.prepad_sigma)
        return _t(x)

    def _history_source(self, d: _Demo, field: str) -> tuple[np.ndarray, np.ndarray]:
        """A long history's processed stream and its frame count at each obs step (T,)."""
        if field == "force_history":
            return d.wrench, frames_at(d.obs_index, d.wrench_rate, self.cfg.history_rate)
        # joint_state sample t is the newest at obs t
        return d.joint_history, frames_at(np.arange(d.T), d.control_rate, self.cfg.history_rate)

    def _ta_vla(self, d: _Demo, t: int) -> dict:
        rate = self.cfg.history_rate
        current = frames_at(d.obs_index[t], d.wrench_rate, rate) - 1
        window = window_indices(current, tap_offsets(self.cfg.wrench_window_s, self.cfg.wrench_taps, rate),
                                len(d.wrench))
        per_step = int(round(d.wrench_rate / d.control_rate))
        future = future_sample_indices(d.obs_index, t, self.cfg.action_horizon, d.num_wrench, per_step)
        return {"wrench_window": _t(d.wrench[window]),
                "future_wrench": _t(d.wrench[frames_at(future, d.wrench_rate, rate) - 1])}

    # ------------------------------------------------------------------ images (read lazily, never cached)

    def _file(self, path: str) -> h5py.File:
        if os.getpid() != self._handles_pid:  # a forked DataLoader worker must open its own handles
            self._handles, self._handles_pid = {}, os.getpid()
        if path not in self._handles:
            self._handles[path] = h5py.File(path, "r")
        return self._handles[path]

    def _images(self, d: _Demo, idx: np.ndarray) -> torch.Tensor:
        """(K, V, 3, h, w) float in [-1, 1] of cams at steps idx."""
        obs = self._file(d.path)["data"][d.name]["obs"]
        uniq, inverse = np.unique(idx, return_inverse=True)  # clamped steps repeat: read each frame once
        # one frame = one chunk: plain per-frame reads are ~100x faster than h5py's fancy indexing
        views = [np.stack([ds[j] for j in uniq])[inverse] for ds in (obs[f"{c}_rgb"] for c in self.cfg.cams)]
        return images_to_tensor(np.stack(views, axis=1))

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}  # open HDF5 handles do not pickle (spawned workers)
        return state


def check_items_per_history(items_per_history: int, batch_size: int) -> None:
    """data.items_per_history must be >= 1 and divide the batch (a batch is whole groups)."""
    if items_per_history < 1 or batch_size % items_per_history:
        raise ValueError(f"data.items_per_history={items_per_history} must be >= 1 and divide "
                         f"data.batch_size={batch_size}")


class HistoryGroupBatchSampler(Sampler):
    """Batches of (item, history group) pairs: `batch_size // items_per_history` anchor items drawn by
    `weights`, each with `items_per_history - 1` more items of the anchor's demo (drawn by the weights within
    that demo). A group id is never reused, so every group gets its own pre-pad draw, epoch after epoch."""

    def __init__(self, weights: torch.Tensor, demo_ends: np.ndarray, batch_size: int, items_per_history: int,
                 num_batches: int, seed: int = 0):
        check_items_per_history(items_per_history, batch_size)
        self.weights, self.ends = weights.double(), np.asarray(demo_ends)
        self.batch_size, self.per_history, self.num_batches = int(batch_size), int(items_per_history), int(num_batches)
        self.generator = torch.Generator().manual_seed(seed)
        self.next_group = 0

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self):
        for _ in range(self.num_batches):
            anchors = torch.multinomial(self.weights, self.batch_size // self.per_history, replacement=True,
                                        generator=self.generator).tolist()
            batch = []
            for anchor in anchors:
                d = int(np.searchsorted(self.ends, anchor, side="right"))
                start, end = (int(self.ends[d - 1]) if d else 0), int(self.ends[d])
                others = []
                if self.per_history > 1:
                    others = (torch.multinomial(self.weights[start:end], self.per_history - 1, replacement=True,
                                                generator=self.generator) + start).tolist()
                batch += [(i, self.next_group) for i in [anchor, *others]]
                self.next_group += 1
            yield batch


# ----------------------------------------------------------------------------- collate


def _collate_events(values: list[dict]) -> dict[str, torch.Tensor]:
    # Tasks count different events: the union of names, -1 where an item's task has no such event.
    names = sorted({k for v in values for k in v})
    return {k: torch.stack([v.get(k, torch.tensor(-1)) for v in values]) for k in names}


def vla_collate(items: list[dict]) -> dict:
    """Stack tensors, right-pad the variable-length histories (+ <key>_mask, True = valid), list strings."""
    out = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if key in VARIABLE_KEYS:
            out[key], out[f"{key}_mask"] = pad_collate(values)
        elif isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(values[0], dict):
            out[key] = _collate_events(values)
        else:
            out[key] = values
    return out
