"""The three tasks as Gymnasium environments, so any policy of the ecosystem can be evaluated on them.

    import fmvla.gym_envs  # registers fmvla/Buttons-v0, fmvla/Wipe-v0, fmvla/Cups-v0
    env = gymnasium.make("fmvla/Buttons-v0", render=True)
    obs, info = env.reset(seed=3, options={"target": 2})

The conventions follow LeRobot's simulation envs (gym_pusht, gym_aloha): a `Dict` observation of arrays,
a `Box` action space, the instruction as `info["task"]` (and `env.unwrapped.instruction`), and
`info["is_success"]` at the end. Keyword arguments are the task's env options (conf/task/<task>.yaml
gives the defaults). Observations:

    joint_state (16,)  eef_pose (14,)  object_state (D,)  <cam>_rgb (h, w, 3) uint8 when render=True
    wrench (k, 12)     the k = wrench_freq / control_freq samples of both wrists (right fx..mz, then left)
                       since the previous step; at reset the first sample fills every row

`terminated` is the task's own end (success or an unrecoverable failure), `truncated` the time limit;
`info` holds the ground-truth events so far and, at the end, `success` and `failure_reason`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fmvla.shapes import ACTION_DIM, ARMS, EEF_POSE_DIM, JOINT_STATE_DIM

TASK_IDS = {"buttons": "fmvla/Buttons-v0", "wipe": "fmvla/Wipe-v0", "cups": "fmvla/Cups-v0"}
WRENCH_NAMES = [f"{arm}_{axis}" for arm in ARMS for axis in ("fx", "fy", "fz", "mx", "my", "mz")]


class FmvlaGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, render_mode: str | None = None, **env_kwargs):
        from fmvla.config import task_env_and_expert_kwargs
        from fmvla.tasks.registry import make_env

        defaults, _ = task_env_and_expert_kwargs(task)
        self.task = task
        self.render_mode = render_mode
        if render_mode == "rgb_array":  # render() needs the cameras on
            env_kwargs.setdefault("render", True)
        self.env = make_env(task, **{**defaults, **env_kwargs})
        self._per_step = int(round(self.env.wrench_freq / self.env.control_freq))
        obs = self.env.reset(seed=0)
        box = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        fields = {"joint_state": box(JOINT_STATE_DIM), "eef_pose": box(EEF_POSE_DIM), "object_state": box(len(obs["object_state"])),
                  "wrench": spaces.Box(-np.inf, np.inf, (self._per_step, 12), np.float32)}
        for cam in self.env.camera_keys:
            fields[f"{cam}_rgb"] = spaces.Box(0, 255, obs[f"{cam}_rgb"].shape, np.uint8)
        self.observation_space = spaces.Dict(fields)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    @property
    def instruction(self) -> str:
        return self.env.instruction

    def _obs(self, native: dict) -> dict:
        new = np.concatenate([native["wrench_new"][arm] for arm in ARMS], axis=1).astype(np.float32)
        if len(new) < self._per_step:  # the reset observation holds one sample: hold it
            new = np.repeat(new[-1:], self._per_step, axis=0)
        out = {"joint_state": native["joint_state"].astype(np.float32), "eef_pose": native["eef_pose"].astype(np.float32),
               "object_state": native["object_state"].astype(np.float32), "wrench": new}
        for cam in self.env.camera_keys:
            out[f"{cam}_rgb"] = native[f"{cam}_rgb"]
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # Gymnasium's own stream picks the episode
            seed = int(self.np_random.integers(2**31))
        target = (options or {}).get("target")
        native = self.env.reset(seed=seed, target=target)
        return self._obs(native), {"task": self.instruction, "events": dict(native["events_so_far"]),
                                   "target": int(self.env.target)}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action: shape {action.shape}, expected ({ACTION_DIM},)")
        native, reward, done, info = self.env.step(action)
        reason = info.get("failure_reason")
        truncated = bool(done and self.env.timestep >= self.env.horizon)  # the time limit, whatever the reason
        terminated = bool(done and not truncated)
        out = {"task": self.instruction, "events": info["events"], "time": info["time"],
               "is_success": bool(info["success"]), "success": bool(info["success"]), "failure_reason": reason}
        return self._obs(native), float(reward), terminated, truncated, out

    def render(self):
        cam = self.env.camera_keys[0] if self.env.camera_keys else None
        if cam is None:
            raise ValueError("render(): make the env with render=True (cameras on)")
        return self.env.render_view(cam)

    def close(self):
        self.env.close()


for _task, _id in TASK_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="fmvla.gym_envs:FmvlaGymEnv", kwargs={"task": _task})

__all__ = ["FmvlaGymEnv", "TASK_IDS", "WRENCH_NAMES"]
