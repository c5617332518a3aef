"""The wipe task: bowl and sponge physics, the stroke/round detector, its failure reasons, the expert."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.shapes import ACTION_DIM
from fmvla.tasks.registry import make_env, make_expert
from fmvla.tasks.rollout import expert_rng, record_expert_episode
from fmvla.tasks.wipe import wipe_instruction


@pytest.fixture(scope="module")
def wipe_kwargs():
    from fmvla.config import task_env_and_expert_kwargs

    return task_env_and_expert_kwargs("wipe")


@pytest.fixture(scope="module")
def wipe_env(wipe_kwargs):
    env = make_env("wipe", **wipe_kwargs[0])
    yield env
    env.close()


def run(env, kwargs, seed, target, **overrides):
    env_kwargs, expert_cfg = kwargs
    return record_expert_episode(env, task="wipe", seed=seed, env_kwargs=env_kwargs, target=target,
                                 expert_config={**expert_cfg, **overrides})


def test_instructions_are_the_papers():
    assert [wipe_instruction(n) for n in (1, 2, 3)] == [
        "Wipe the bowl with a sponge back and forth for one round.",
        "Wipe the bowl with a sponge back and forth for two rounds.",
        "Wipe the bowl with a sponge back and forth for three rounds."]


def test_reset_and_step(wipe_env):
    obs = wipe_env.reset(seed=2)
    assert obs["object_state"].shape == (14,)  # sponge pose + bowl pose, nothing hidden
    assert obs["instruction"] == wipe_instruction(wipe_env.target)
    for _ in range(3):
        obs, _, done, info = wipe_env.step(np.zeros(ACTION_DIM))
    assert not done and info["events"] == {"round": 0, "stroke": 0}
    assert not wipe_env.sponge_touches_bowl()  # the sponge starts on the table, beside the bowl
    assert wipe_env.failure_detail() == "sponge never grasped"


def test_expert_wipes_one_round_and_releases(wipe_env, wipe_kwargs):
    ep = run(wipe_env, wipe_kwargs, seed=3, target=1)
    assert ep.success, ep.failure_reason
    assert len(ep.event_times["stroke"]) == 2 and len(ep.event_times["round"]) == 1
    assert ep.events["round"][-1] == 1 and ep.obs["joint_state"][-1, 14] > 0.8  # released: gripper open
    assert wipe_env.failure_detail() is None  # grasped, and released over the bowl


def test_partial_pass_is_not_counted(wipe_env, wipe_kwargs):
    ep = run(wipe_env, wipe_kwargs, seed=4, target=1, partial_last=True)
    assert len(ep.event_times["round"]) == 0 and not ep.success
    assert ep.failure_reason == "undercount"


def test_pass_that_loses_contact_is_not_counted(wipe_env, wipe_kwargs):
    ep = run(wipe_env, wipe_kwargs, seed=5, target=1, lift_mid_stroke=True)
    assert wipe_env.broken_strokes >= 1
    assert len(ep.event_times["round"]) == 0
    assert not ep.success and ep.failure_reason == "contact_broken"


def test_extra_round_fails_as_overcount(wipe_env, wipe_kwargs):
    ep = run(wipe_env, wipe_kwargs, seed=6, target=1, rounds=2)
    assert not ep.success and ep.failure_reason == "overcount"
    assert ep.info["duration_s"] < ep.event_times["round"][-1] + 0.2  # ended at the extra round


def test_round_starts_look_the_same_but_wrench_history_differs(wipe_kwargs):
    env_kwargs, expert_cfg = wipe_kwargs
    env = make_env("wipe", **{**env_kwargs, "render": True})
    env.reset(seed=21, target=2)
    expert = make_expert("wipe", env, expert_rng(21), expert_cfg)
    snapshots, done = {}, False
    while not done:
        action = expert.act()
        phase = expert.phase_name
        obs, _, done, info = env.step(action)
        if phase.startswith("dwell_") and phase[6:].isdigit():
            snapshots[int(phase[6:])] = (obs, info["events"]["round"], env.wrench_history("right", clean=True).copy())
    assert env.outcome == (True, None)
    (first, r0, hist0), (second, r1, hist1) = snapshots[0], snapshots[1]
    assert (r0, r1) == (0, 1)
    np.testing.assert_allclose(second["object_state"][:3], first["object_state"][:3], atol=0.005)  # sponge pos
    np.testing.assert_allclose(second["object_state"][3:7], first["object_state"][3:7], atol=0.02)  # its quat
    np.testing.assert_allclose(second["object_state"][7:], first["object_state"][7:], atol=1e-6)  # the bowl
    np.testing.assert_allclose(second["eef_pose"][:3], first["eef_pose"][:3], atol=0.005)
    np.testing.assert_allclose(second["joint_state"], first["joint_state"], atol=0.03)
    for cam in ("head", "right_wrist", "left_wrist"):
        diff = np.abs(second[f"{cam}_rgb"].astype(int) - first[f"{cam}_rgb"].astype(int)).mean()
        assert diff < 3.0, (cam, diff)
    # The drag of a round, there and back, shows as lateral force of both signs; none before it.
    fy0, fy1 = hist0[:, 1], hist1[:, 1]
    assert np.abs(fy0).max() < 5.0
    assert fy1.max() > 8.0 and fy1.min() < -8.0
    env.close()


def test_expert_closes_at_its_grasp_height(wipe_env, wipe_kwargs):
    from fmvla.tasks.expert_base import hand_pos

    env_kwargs, expert_cfg = wipe_kwargs
    heights = {}
    for grasp in ((0.016, 0.016), (0.004, 0.004), (0.0, 0.012)):
        wipe_env.reset(seed=5, target=1)
        expert = make_expert("wipe", wipe_env, expert_rng(5), {**expert_cfg, "grasp_height": grasp})
        while expert.phase_name != "close":
            wipe_env.step(expert.act())
        heights[grasp] = (float(hand_pos(wipe_env, "right")[2] - wipe_env.sponge_pos()[2]), expert.press, expert.grasp_height)
    assert abs(heights[(0.016, 0.016)][0] - 0.016) < 0.003 and abs(heights[(0.004, 0.004)][0] - 0.004) < 0.003
    assert heights[(0.016, 0.016)][1] == heights[(0.004, 0.004)][1]  # a fixed height draws nothing: same demo otherwise
    assert 0.0 <= heights[(0.0, 0.012)][2] <= 0.012
