"""One recorded episode, in memory: what a rollout produces and what the HDF5 store writes.

Time bases (see also docs in README "Dataset layout"):
- control steps t = 0..T-1: obs[t], states[t] are taken BEFORE actions[t] is applied
  (robomimic convention); obs time of step t is t / control_freq seconds.
- wrench samples k = 0..N-1 at exactly wrench_freq (100 Hz): sample k is taken at k / wrench_freq s,
  inside the physics substeps. obs_wrench_index[t] is the index of the newest sample that exists at
  obs t (so wrench[: obs_wrench_index[t] + 1] is the causal history a policy may see at step t).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Episode:
    task: str
    seed: int
    target: int  # the instruction's target (N presses / rounds; cups: 0 front, 1 back)
    instruction: str
    env_kwargs: dict  # JSON-serialisable kwargs that rebuild the env (make_env(task, **env_kwargs))
    layout: dict  # JSON-serialisable randomised scene parameters (object positions, ...)
    actions: np.ndarray  # (T, A) float32, in [-1, 1]
    states: np.ndarray  # (T, S) float64 flattened MuJoCo states at each obs
    obs: dict[str, np.ndarray]  # joint_state (T,16), eef_pose (T,14), object_state (T,D), time (T,), <cam>_rgb (T,H,W,3)
    wrench: dict[str, np.ndarray]  # "right", "left" -> (N, 6) float32, noisy as recorded
    wrench_clean: dict[str, np.ndarray]  # "right", "left" -> (N, 6) float32, noise-free sensor reading
    wrench_time: np.ndarray  # (N,) float64 seconds
    obs_wrench_index: np.ndarray  # (T,) int64
    events: dict[str, np.ndarray]  # event name -> (T,) int32 cumulative count at obs t
    event_times: dict[str, np.ndarray]  # event name -> (n_events,) float64 seconds
    success: bool
    failure_reason: str | None = None
    info: dict = field(default_factory=dict)  # extra JSON-serialisable facts (expert params, ...)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_wrench_samples(self) -> int:
        return int(self.wrench_time.shape[0])
