"""The tasks as Gymnasium environments: registered ids, spaces that pass Gymnasium's own checker, and a
seeded rollout equal to the native env's."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fmvla.gym_envs  # noqa: F401  (registers the ids)
from fmvla.config import task_env_and_expert_kwargs
from fmvla.shapes import ARMS
from fmvla.tasks.registry import make_env


@pytest.mark.parametrize("task, env_id", [("buttons", "fmvla/Buttons-v0"), ("wipe", "fmvla/Wipe-v0"),
                                          ("cups", "fmvla/Cups-v0")])
def test_gymnasium_checker_passes_and_a_seeded_rollout_equals_the_native_env(task, env_id):
    env = gymnasium.make(env_id, disable_env_checker=True)
    check_env(env.unwrapped, skip_render_check=True)
    native = make_env(task, **task_env_and_expert_kwargs(task)[0])
    obs, info = env.reset(seed=21, options={"target": env.unwrapped.env.targets[-1]})
    ref = native.reset(seed=21, target=native.targets[-1])
    assert info["task"] == ref["instruction"] and info["target"] == native.targets[-1]
    rng = np.random.default_rng(0)
    for _ in range(6):
        action = rng.uniform(-0.3, 0.3, 14).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        ref, _, done, ref_info = native.step(action)
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(obs["joint_state"], ref["joint_state"])
        np.testing.assert_array_equal(obs["object_state"], ref["object_state"].astype(np.float32))
        wrench = np.concatenate([ref["wrench_new"][arm] for arm in ARMS], axis=1)
        np.testing.assert_array_equal(obs["wrench"], wrench)
        assert info["events"] == ref_info["events"] and not (terminated or truncated or done)
    env.close()
    native.close()


def test_rendered_observations_and_the_time_limit_truncates():
    env = gymnasium.make("fmvla/Buttons-v0", render=True, cameras=["head"], horizon_s=0.5)
    obs, _ = env.reset(seed=1)
    assert obs["head_rgb"].dtype == np.uint8 and obs["head_rgb"].shape == (64, 64, 3)
    assert obs["wrench"].shape == (5, 12)
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(np.zeros(14, np.float32))
        if terminated or truncated:
            break
    assert truncated and not terminated and info["failure_reason"] == "timeout" and not info["is_success"]
    env.close()
    shown = gymnasium.make("fmvla/Buttons-v0", render_mode="rgb_array", cameras=["head"])
    shown.reset(seed=2)
    assert shown.render().shape == (64, 64, 3)  # render_mode turns the cameras on
    shown.close()
