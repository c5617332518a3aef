"""Run one episode in a task env and record it as an `Episode` (the unit the store writes)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from fmvla.shapes import ARMS
from fmvla.tasks.base import BimanualWrenchEnv
from fmvla.tasks.demo_noise import ActionNoise, check_noise_phases, noise_configs, noise_rng
from fmvla.tasks.episode import Episode
from fmvla.tasks.registry import make_expert

PER_STEP_OBS = ("joint_state", "eef_pose", "object_state", "time")


def expert_rng(seed: int) -> np.random.Generator:
    """The expert's own random stream: independent of the env's, reproducible from the episode seed."""
    return np.random.default_rng([int(seed), 7919])


def record_episode(
    env: BimanualWrenchEnv,
    act: Callable[[dict], np.ndarray],
    *,
    task: str,
    seed: int,
    env_kwargs: dict,
    target: int | None = None,
    on_reset: Callable[[], None] | None = None,
    execute: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Episode:
    """Reset to `seed`, step `act(obs)` until the env ends the episode, return the full record.

    `execute` maps the recorded action to the one the robot executes (DART noise); by default they are
    the same."""
    obs = env.reset(seed=seed, target=target)
    if on_reset is not None:
        on_reset()
    keys = PER_STEP_OBS + tuple(f"{cam}_rgb" for cam in env.camera_keys)
    frames = {k: [] for k in keys}
    states, actions, wrench_index = [], [], []
    events = {name: [] for name in env.task_event_counts()}
    done, info = False, {}
    while not done:
        for k in keys:
            frames[k].append(obs[k])
        states.append(env.flat_state())
        wrench_index.append(int(obs["wrench_index"]))
        for name, count in env.task_event_counts().items():
            events[name].append(count)
        action = np.asarray(act(obs), dtype=np.float32)
        actions.append(action)
        obs, _, done, info = env.step(action if execute is None else execute(action))
    success, reason = env.outcome if env.outcome else (False, "not finished")
    return Episode(
        task=task,
        seed=int(seed),
        target=int(env.target),
        instruction=env.instruction,
        env_kwargs=dict(env_kwargs),
        layout=env.layout,
        actions=np.stack(actions),
        states=np.stack(states),
        obs={k: np.stack(v) for k, v in frames.items()},
        wrench={arm: env.wrench_history(arm).copy() for arm in ARMS},
        wrench_clean={arm: env.wrench_history(arm, clean=True).copy() for arm in ARMS},
        wrench_time=env.wrench_times(),
        obs_wrench_index=np.asarray(wrench_index, dtype=np.int64),
        events={k: np.asarray(v, dtype=np.int32) for k, v in events.items()},
        event_times={k: np.asarray(v, dtype=np.float64) for k, v in env.event_times().items()},
        success=bool(success),
        failure_reason=reason,
        info={"final_events": info.get("events", {}), "duration_s": float(env.episode_time)},
    )


def record_expert_episode(env, *, task: str, seed: int, env_kwargs: dict, expert_config: dict | None = None,
                          target: int | None = None) -> Episode:
    """One expert demo. `expert_config["action_noise"]` (an `ActionNoiseConfig` mapping or a list of
    them), if given, perturbs what is executed and not what is recorded, until the expert's last phase is
    done (the episode ends only once the robot stands still); the rest configures the task's expert."""
    expert_config = dict(expert_config or {})
    processes = noise_configs(expert_config.pop("action_noise", None))
    holder = {}

    def start_expert():
        holder["expert"] = expert = make_expert(task, env, expert_rng(seed), expert_config)
        if any(c.phases for c in processes):  # listing every target's phases replans the expert
            check_noise_phases(processes, expert.possible_phases())
        holder["noises"] = [ActionNoise(config, env.control_freq, noise_rng(seed, i))
                            for i, config in enumerate(processes)]

    def execute(action):
        expert = holder["expert"]
        if not expert.finished:
            for noise in holder["noises"]:
                action = noise.executed(action, expert.phase_name)
        return action

    episode = record_episode(env, lambda obs: holder["expert"].act(), task=task, seed=seed, env_kwargs=env_kwargs,
                             target=target, on_reset=start_expert, execute=execute)
    episode.info["expert"] = holder["expert"].describe()
    active = [dataclasses.asdict(c) for c in processes if c.std > 0]
    if active:
        episode.info["action_noise"] = active[0] if len(active) == 1 else active
    episode.info["phases"] = holder["expert"].phase_log
    return episode
