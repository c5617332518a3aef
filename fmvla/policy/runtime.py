"""The policy as evaluation and a real robot use it: `load_policy(ckpt)`, `reset()`, `observe(obs)`,
`act(obs) -> action chunk`.

The policy keeps its own online history: every control step's observation must reach it (`observe`
on the steps between re-plans, `act` when a new chunk is wanted), because the wrench arrives as the
new 100 Hz samples of that step (`obs["wrench_new"]`). Histories are processed online exactly as the
training windows were built offline (same causal resample + EMA, same normalisers, same tap offsets,
tested equal), and the frozen VAE and the GRU run as streaming encoders, so a call costs the same at
10 s as at 10 min of history.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from fmvla.data.action_repr import (
    chunk_origin,
    hand_positions,
    is_goal_repr,
    latched_origin,
    row_positions,
    select_dual,
    shift_positions,
    to_env_action,
)
from fmvla.data.online_wrench import OnlineWrenchProcessor
from fmvla.data.vla_dataset import (
    denormalize_actions,
    images_to_tensor,
    lowdim_observation,
    normalizers_from_state_dict,
    stride_offsets,
    tap_offsets,
    window_indices,
)
from fmvla.modules.history_encoder import CheckpointError, check_history, read_checkpoint
from fmvla.policy.checkpoint import CHECKPOINT_KEY, build_policy
from fmvla.policy.ensemble import TemporalEnsemble, check_decay
from fmvla.policy.gripper_hold import GripperHold, check_gripper_hold
from fmvla.policy.model import VLAPolicy
from fmvla.policy.noise_seed import replan_noise_seed
from fmvla.policy.stall import StallWatch, check_unstick
from fmvla.shapes import ACTION_GRIPPER_DIMS


class Policy:
    """`temporal_ensemble`: null, or the decay m with which each step executes the weighted mean of every chunk
    predicted for it so far (fmvla.policy.ensemble); it needs every step observed, as the history does.
    `hold_latch_mm` (goal representations): null, or a distance; a chunk whose goals move less than it is
    executed from the last commanded goal (`fmvla.data.action_repr.latched_origin`), so holding still
    keeps one goal.
    `sample_temperature`: the scale of the flow's starting noise at each re-plan (1: the distribution it was
    trained on; 0: the same chunk for the same history, the flow's path from the noise's mean).
    `gripper_temperature`: that scale on the grippers' channels alone (None: `sample_temperature`), so that
    the open/close decision can stay sampled while the positions come from the noise's mean.
    `gripper_hold_s`: null, or a duration; once a gripper's executed command changes between open and closed,
    it keeps that command for this long (fmvla.policy.gripper_hold).
    `unstick_s`: null, or a duration; once both hands have held still this long, each re-plan samples at
    temperature 1 on every channel until they move (fmvla.policy.stall)."""

    def __init__(self, model: VLAPolicy, meta: dict, device: str | torch.device = "cpu",
                 temporal_ensemble: float | None = None, hold_latch_mm: float | None = None,
                 sample_temperature: float = 1.0, gripper_temperature: float | None = None,
                 gripper_hold_s: float | None = None, unstick_s: float | None = None):
        self.model = model.to(device).eval()
        self.sample_temperature = check_temperature(sample_temperature)
        self.gripper_temperature = check_temperature(gripper_temperature, "gripper_temperature", none_ok=True)
        decay = check_decay(temporal_ensemble)
        self._ensemble = TemporalEnsemble(decay) if decay is not None else None
        self.meta, self.device = meta, torch.device(device)
        self.cfg = model.cfg
        self.norms = normalizers_from_state_dict(meta["data_meta"]["normalizers"])
        self.window = meta["data_meta"]["window"]
        self.hold_latch_m = check_hold_latch(hold_latch_mm, self.action_repr, decay)
        self.run_config = meta.get("run_config") or {}
        self.control_freq = float(meta["data_meta"].get("control_freq", self.cfg.control_freq))
        self.wrench_freq = float(meta["data_meta"].get("wrench_freq", 100.0))
        # chunk_dual: relative goals below this motion over a chunk (m); settable to try another threshold
        self.dual_hold_m = float(self.window.get("dual_hold_mm", 5.0)) / 1000.0
        self._noise_scale = noise_scale(self.model.target_dim, self.sample_temperature, self.gripper_temperature)
        self.gripper_hold_s = check_gripper_hold(gripper_hold_s)
        self._gripper_hold = None if self.gripper_hold_s is None else GripperHold(
            max(1, round(self.gripper_hold_s * self.control_freq)), ACTION_GRIPPER_DIMS)
        self.unstick_s = check_unstick(unstick_s)
        self._stall = None if self.unstick_s is None else StallWatch(max(1, round(self.unstick_s * self.control_freq)))
        self.reset()

    # ----------------------------------------------------------------- facts
    @property
    def task(self) -> str | None:
        tasks = self.meta["data_meta"].get("tasks") or [None]
        return tasks[0]

    @property
    def task_config(self) -> dict:
        return dict(self.run_config.get("task") or {})

    # ----------------------------------------------------------------- buffers
    def reset(self, seed: int | None = None) -> None:
        """Start an episode. `seed`: the flow's noise for its re-plans comes from generators seeded from it
        (fmvla.policy.noise_seed), so its chunks depend on this seed alone; None: torch's global generator."""
        if seed is not None:
            replan_noise_seed(seed, 0)  # refuses a bad seed here, not at the first re-plan
        self._episode_seed = seed
        m = self.cfg.memory
        self._states: list[np.ndarray] = []
        self._frames: list[np.ndarray] = []  # images (V, h, w, 3) uint8 or object_state per step (pi-MEM history)
        self._force = OnlineWrenchProcessor(self.wrench_freq, self.window["history_rate"], self.window["ema_alpha"],
                                            self.norms.get("wrench"))
        self._force_frames: list[np.ndarray] = []  # TA-VLA's window taps read them
        self._joint = OnlineWrenchProcessor(self.control_freq, self.window["history_rate"], self.window["ema_alpha"],
                                            self.norms.get("joint_history"))
        memory = self.model.memory
        self._memory = memory.kind.online(memory.encoder, self.device) if memory is not None else None
        self._needs_force = m.long_history == "force" or m.force_window
        self._steps = 0
        self._hands: np.ndarray | None = None  # the newest observed hand positions (2, 3)
        self._chunk_start: np.ndarray | None = None  # the hand positions the current chunk is relative to
        self._plans = self._held = 0  # chunks predicted / of them executed as relative goals (chunk_dual)
        self._latched = self._latch_plans = 0  # chunks started at the last commanded goal / chunks (hold_latch_mm)
        self._last_chunk: tuple | None = None  # (chunk, origin, steps observed when it was predicted)
        if self._ensemble is not None:
            self._ensemble.reset()
        if self._gripper_hold is not None:
            self._gripper_hold.reset()
        self._replans = self._unstuck = 0  # re-plans / of them sampled at temperature 1 out of a stall (unstick_s)
        if self._stall is not None:
            self._stall.reset()

    def observe(self, obs: dict) -> None:
        """Take one control step's observation into the history buffers (call it every step)."""
        state = check_history(np.asarray(obs["joint_state"])[None], self.cfg.state_dim, "obs['joint_state']")[0]
        self._states.append(state)
        if "eef_pose" in obs:
            self._hands = hand_positions(obs["eef_pose"])
            if self._stall is not None:
                self._stall.observe(self._hands)
        elif self._stall is not None:
            raise ValueError("unstick_s needs obs['eef_pose'] (the hands' positions) at every step")
        if self.cfg.obs == "rgb":
            self._frames.append(np.stack([obs[f"{c}_rgb"] for c in self.cfg.cameras]))
        else:
            # checkpoints from before the options have no keys: absolute poses only, quaternions
            lowdim = lowdim_observation(obs, self.window.get("lowdim_hand_relative", False),
                                        self.window.get("lowdim_rotation", "quat"), self.window.get("lowdim_near_mm"))
            if lowdim.shape[-1] != self.cfg.lowdim_dim:
                raise ValueError(f"obs['object_state'] + obs['eef_pose'] give {lowdim.shape[-1]} values, the policy was "
                                 f"trained on {self.cfg.lowdim_dim} (another task, or an env option that changes "
                                 "object_state, e.g. cups' observe_uncovered_block: match the checkpoint's task config)")
            self._frames.append(lowdim)
        new_frames = {}  # this step's processed frames of each long history
        if self._needs_force:
            arms = self.window.get("arms", ["right"])
            raw = np.concatenate([np.asarray(obs["wrench_new"][a], dtype=np.float64).reshape(-1, 6) for a in arms], 1)
            new_frames["force"] = self._force.push(raw) if len(raw) else np.zeros((0, raw.shape[1]))
            self._force_frames.extend(new_frames["force"])
        if self.cfg.memory.long_history == "joint_state":
            new_frames["joint_state"] = self._joint.push(state[None])
        if self._memory is not None:
            self._memory.observe(obs, new_frames)
        self._steps += 1

    # ----------------------------------------------------------------- acting
    def _batch(self, instruction: str) -> dict:
        m, T = self.cfg.memory, len(self._states)
        batch = {"instruction": [instruction],
                 "state": self._tensor(self.norms["state"].normalize(self._states[-1]))[None]}
        idx = window_indices(T - 1, stride_offsets(m.visual_frames, m.visual_stride_s, self.control_freq), T)
        if self.cfg.obs == "rgb":
            images = images_to_tensor(np.stack([self._frames[i] for i in idx]))  # (F, V, 3, h, w)
            batch["images"] = (images if m.visual_frames > 1 else images[0])[None].to(self.device)
        else:
            lowdim = self.norms["object_state"].normalize(np.stack([self._frames[i] for i in idx]))
            batch["object_state"] = self._tensor(lowdim if m.visual_frames > 1 else lowdim[0])[None]
        if m.state_window:
            taps = window_indices(T - 1, tap_offsets(m.state_window_s, m.state_taps, self.control_freq), T)
            batch["state_window"] = self._tensor(self.norms["state"].normalize(np.stack([self._states[i]
                                                                                       for i in taps])))[None]
        if m.force_window:
            n = len(self._force_frames)
            if not n:
                raise ValueError("TA-VLA needs wrench samples: obs['wrench_new'] brought none yet")
            taps = window_indices(n - 1, tap_offsets(m.force_window_s, m.force_taps, self.window["history_rate"]), n)
            batch["wrench_window"] = self._tensor(np.stack([self._force_frames[i] for i in taps]))[None]
        if self._memory is not None:
            batch.update(self._memory.inputs(self.device))
        return batch

    def _tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=self.device)

    @property
    def needs_wrench(self) -> bool:
        """Whether observations must carry `wrench_new` (force memories and TA-VLA's window)."""
        return bool(self._needs_force)

    @property
    def observed(self) -> bool:
        """Whether this episode has any observation yet."""
        return bool(self._states)

    @property
    def chunk_start(self) -> np.ndarray | None:
        """The origin (2, 3) of the latest goal chunk's positions (`fmvla.data.action_repr.chunk_origin`)."""
        return self._chunk_start

    @property
    def temporal_ensemble(self) -> float | None:
        return self._ensemble.decay if self._ensemble is not None else None

    @property
    def hold_fraction(self) -> float | None:
        """chunk_dual: the fraction of this episode's chunks executed as relative goals (None otherwise)."""
        if self.action_repr != "chunk_dual":
            return None
        return self._held / max(self._plans, 1)

    @property
    def action_repr(self) -> str:
        return self.window.get("action_repr", "delta")  # checkpoints from before the option: delta

    def noise_from_seed(self, seed: int) -> torch.Tensor:
        """The standard normal (1, H, target_dim) draw a chunk starts from, from a generator seeded with `seed`."""
        gen = torch.Generator().manual_seed(int(seed))
        return torch.randn(1, self.cfg.horizon, self.model.target_dim, generator=gen).to(self.device)

    @torch.no_grad()
    def predict(self, instruction: str, noise: torch.Tensor | None = None) -> np.ndarray:
        """The next chunk from the buffered history, (H, 14), denormalised: env actions (clipped to the action
        space) for action_repr=delta; for the goal representations, rows that `env_action` converts (for
        chunk_dual, the half `select_dual` picked). `noise`: a standard normal (1, H, target_dim) draw to start
        the flow from (None: a fresh one), scaled by `sample_temperature` (and `gripper_temperature`).
        With temporal ensembling, each row is already the mean over the chunks predicted for its step; with
        `gripper_hold_s`, the gripper channels are as they will execute."""
        actions = self._predict_rows(instruction, noise)
        if self._gripper_hold is None:
            return actions
        return self._gripper_hold.apply(actions, self._steps - 1)  # row 0 runs at the step just observed

    def _predict_rows(self, instruction: str, noise: torch.Tensor | None) -> np.ndarray:
        if not self._states:
            raise RuntimeError("predict() before any observe(): call act(obs) or observe(obs) first")
        stalled = self._stall is not None and self._stall.stalled and self._noise_scale is not None
        if noise is None and self._episode_seed is not None:
            noise = self.noise_from_seed(replan_noise_seed(self._episode_seed, self._replans))
        self._replans, self._unstuck = self._replans + 1, self._unstuck + stalled  # counted where it changes the draw
        if self._noise_scale is not None and not stalled:  # `noise` is a standard normal draw; the temperatures scale it
            if noise is None:
                noise = torch.randn(1, self.cfg.horizon, self.model.target_dim, device=self.device)
            noise = self._noise_scale.to(noise.device) * noise
        normed = self.model.sample_actions(self._batch(instruction), noise=noise)[0]
        actions = denormalize_actions(normed.cpu().numpy().astype(np.float64), self.norms)
        if not is_goal_repr(self.action_repr):
            actions = np.clip(actions, -1.0, 1.0)  # the env's action space
            return self._ensemble.add(self._steps - 1, actions) if self._ensemble is not None else actions
        if self._hands is None:
            raise ValueError(f"action_repr={self.action_repr} needs obs['eef_pose'] (the hands' poses)")
        if self.action_repr == "chunk_dual":
            actions, self._chunk_start, held = select_dual(actions, self._hands, self.dual_hold_m)
            self._plans, self._held = self._plans + 1, self._held + held
        else:
            self._chunk_start = chunk_origin(self.action_repr, self._hands)
        if self.hold_latch_m is not None:
            latched = latched_origin(actions, self._last_goal(), self.hold_latch_m)
            if latched is not None:
                self._chunk_start, self._latched = latched, self._latched + 1
            self._latch_plans += 1
            self._last_chunk = (actions, self._chunk_start, self._steps)
        if self._ensemble is None:
            return actions
        # chunk_relative goals move with each chunk's start: ensemble them in the world frame
        world = self._ensemble.add(self._steps - 1, shift_positions(actions, self._chunk_start))
        return shift_positions(world, -self._chunk_start)

    def _last_goal(self) -> np.ndarray | None:
        """The goal (2, 3) of the row executed last: the previous chunk's row for the step just observed
        (its rows run one per observed step; a server learns of the steps between replans the same way)."""
        if self._last_chunk is None:
            return None
        chunk, origin, at = self._last_chunk
        row = min(max(self._steps - at - 1, 0), len(chunk) - 1)
        return origin + row_positions(chunk[row])

    @property
    def unstuck_fraction(self) -> float | None:
        """unstick_s: the fraction of this episode's re-plans sampled at temperature 1 out of a stall."""
        if self._stall is None:
            return None
        return self._unstuck / max(self._replans, 1)

    @property
    def gripper_held_fraction(self) -> float | None:
        """gripper_hold_s: the share of this episode's executed gripper commands the hold replaced."""
        return None if self._gripper_hold is None else self._gripper_hold.replaced_fraction

    @property
    def latched_fraction(self) -> float | None:
        """hold_latch_mm: the fraction of this episode's chunks started at the last commanded goal."""
        if self.hold_latch_m is None:
            return None
        return self._latched / max(self._latch_plans, 1)

    def act(self, obs: dict) -> np.ndarray:
        """Observe `obs` and return the next chunk; execute row k of it with `env_action(chunk[k], obs_k)`,
        obs_k being the newest observation (for action_repr=delta that returns the row as it is)."""
        self.observe(obs)
        return self.predict(str(obs["instruction"]))

    def env_action(self, row, obs: dict) -> np.ndarray:
        """The env action for one chunk row at the newest observation `obs` (training and execution share
        fmvla.data.action_repr, so both read a chunk the same way)."""
        if self.action_repr == "delta":
            return np.asarray(row, dtype=np.float64)
        if self._chunk_start is None:
            raise RuntimeError("env_action() before a chunk: call act(obs) first")
        return to_env_action(row, self._chunk_start, hand_positions(obs["eef_pose"]))


def check_temperature(value, name: str = "sample_temperature", none_ok: bool = False) -> float | None:
    """A temperature setting as a float >= 0 (None kept where `none_ok`), refused otherwise."""
    if value is None and none_ok:
        return None
    try:
        t = float(value)
    except (TypeError, ValueError):
        t = float("nan")
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"{name}={value!r}: expected a number, finite and >= 0 (1: the trained "
                         f"noise, 0: deterministic chunks){' or null' if none_ok else ''}")
    return t


def noise_scale(target_dim: int, temperature: float, gripper_temperature: float | None) -> torch.Tensor | None:
    """Per channel of a chunk row, the scale of the flow's starting noise, (target_dim,); None: all 1 (as trained)."""
    scale = torch.full((target_dim,), float(temperature))
    if gripper_temperature is not None:
        scale[list(ACTION_GRIPPER_DIMS)] = float(gripper_temperature)
    return None if bool((scale == 1.0).all()) else scale


def check_hold_latch(hold_latch_mm, action_repr: str, temporal_ensemble) -> float | None:
    """The `hold_latch_mm` setting in metres (None: off), refused where it has no meaning."""
    if hold_latch_mm is None:
        return None
    try:
        value = float(hold_latch_mm)
    except (TypeError, ValueError):
        raise ValueError(f"hold_latch_mm={hold_latch_mm!r}: expected null or a distance in mm") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"hold_latch_mm={hold_latch_mm!r}: expected null or a distance > 0 mm")
    if not is_goal_repr(action_repr):
        raise ValueError(f"hold_latch_mm: this checkpoint's actions are {action_repr!r}, not position goals "
                         "(data.action_repr=chunk_relative | chunk_absolute | chunk_dual)")
    if temporal_ensemble is not None:
        raise ValueError("hold_latch_mm with temporal_ensemble: both move the executed goals; use one")
    return value / 1000.0


def load_policy(path: str | Path, device: str | torch.device = "cpu", temporal_ensemble: float | None = None,
                hold_latch_mm: float | None = None, sample_temperature: float = 1.0,
                gripper_temperature: float | None = None, gripper_hold_s: float | None = None,
                unstick_s: float | None = None) -> Policy:
    """A Stage-2 checkpoint -> a ready policy; needs nothing but the file (the VAE weights are inside)."""
    ckpt = read_checkpoint(path)
    meta = ckpt.get(CHECKPOINT_KEY)
    if meta is None:
        raise CheckpointError(f"checkpoint {path} is not a Stage-2 policy (no '{CHECKPOINT_KEY}' entry)")
    model = build_policy(meta["policy"], meta["backbone"], meta.get("vae_pipeline"), meta.get("vae_net"),
                         meta.get("tokenizer_model"))
    state = {k[len("policy."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path}: weights do not match its config "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    return Policy(model, meta, device, temporal_ensemble, hold_latch_mm, sample_temperature, gripper_temperature,
                  gripper_hold_s, unstick_s)
