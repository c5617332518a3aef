"""DART demos: the executed position commands are perturbed in bursts, the recorded ones stay the expert's."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.tasks.demo_noise import ActionNoise, ActionNoiseConfig, noise_configs
from fmvla.tasks.rollout import record_expert_episode


def test_perturbation_has_its_configured_std_correlation_and_duty():
    cfg = ActionNoiseConfig(std=0.1, corr_s=0.5, duty=0.4, burst_s=1.0)
    noise = ActionNoise(cfg, control_freq=20, rng=np.random.default_rng(0))
    action = np.full(14, 0.3, dtype=np.float32)
    perturbations = np.stack([noise.executed(action) - action for _ in range(40000)])
    on = np.abs(perturbations).sum(axis=1) > 0
    assert abs(on.mean() - 0.4) < 0.05
    pos = perturbations[on][:, [0, 1, 2, 7, 8, 9]]
    assert abs(pos.std() - 0.1) < 0.015
    runs = perturbations[1:][on[1:] & on[:-1], 0], perturbations[:-1][on[1:] & on[:-1], 0]
    assert abs(np.corrcoef(*runs)[0, 1] - np.exp(-1 / 10)) < 0.03  # corr_s x control_freq = 10 steps
    untouched = [3, 4, 5, 6, 10, 11, 12, 13]  # rotations and grippers
    assert np.all(perturbations[:, untouched] == 0)


def test_no_noise_returns_the_action_itself():
    noise = ActionNoise(ActionNoiseConfig(), control_freq=20, rng=np.random.default_rng(0))
    action = np.ones(14, dtype=np.float32)
    assert noise.executed(action) is action


@pytest.mark.parametrize("bad", [{"std": -0.1}, {"duty": 0.0}, {"burst_s": 0.0}, {"arms": ["middle"]}, {"sdt": 0.1}])
def test_bad_noise_config_names_the_field(bad):
    with pytest.raises(ValueError, match="expert.action_noise"):
        ActionNoiseConfig.from_dict(bad)


def _replay(env, episode):
    """The recorded actions executed open loop from the episode's reset: the hand positions seen (until
    the replay's episode ends)."""
    env.reset(seed=episode.seed, target=episode.target)
    seen, done = [], False
    for action in episode.actions:
        seen.append(env.eef_pose()[0:3].copy())
        if done:
            break
        _, _, done, _ = env.step(action)
    return np.stack(seen)


@pytest.mark.parametrize("std", [0.0, 0.15])
def test_demo_records_the_experts_commands_not_the_perturbed_ones(buttons_env, buttons_env_kwargs, std):
    noise = {"std": std, "corr_s": 0.5, "duty": 0.5, "burst_s": 1.0}
    episode = record_expert_episode(buttons_env, task="buttons", seed=3, env_kwargs=buttons_env_kwargs,
                                    expert_config={"action_noise": noise}, target=1)
    assert episode.success or std > 0, episode.failure_reason  # a perturbation may press a button once more
    assert ("action_noise" in episode.info) == (std > 0)
    recorded = episode.obs["eef_pose"][:, 0:3]
    replayed = _replay(buttons_env, episode)
    offset = np.linalg.norm(replayed - recorded[: len(replayed)], axis=1).max()
    if std == 0:
        assert offset < 1e-9  # what was recorded is what ran: a replay retraces it exactly
    else:
        assert offset > 0.01  # what ran was perturbed: the clean commands alone go elsewhere


def test_bursts_run_only_in_the_listed_phases():
    cfg = ActionNoiseConfig(std=0.1, duty=1.0, phases=("reach",))
    noise = ActionNoise(cfg, control_freq=20, rng=np.random.default_rng(0))
    action = np.zeros(14, dtype=np.float32)
    phases = ["reach"] * 50 + ["press"] * 50 + ["reach"] * 50
    moved = np.array([np.abs(noise.executed(action, phase)).sum() > 0 for phase in phases])
    assert moved[:50].all() and not moved[50:100].any() and moved[100:].all()


def test_unknown_noise_phase_is_refused_with_the_experts_phases(buttons_env, buttons_env_kwargs):
    noise = {"std": 0.1, "phases": ["reach_the_moon"]}
    with pytest.raises(ValueError, match=r"expert.action_noise.phases.*reach_the_moon"):
        record_expert_episode(buttons_env, task="buttons", seed=3, env_kwargs=buttons_env_kwargs,
                              expert_config={"action_noise": noise}, target=1)


def test_noise_limited_to_one_phase_leaves_the_steps_before_it_as_the_clean_demo(buttons_env, buttons_env_kwargs):
    clean = record_expert_episode(buttons_env, task="buttons", seed=3, env_kwargs=buttons_env_kwargs, target=1)
    second = clean.info["phases"][1][0]
    noisy = record_expert_episode(buttons_env, task="buttons", seed=3, env_kwargs=buttons_env_kwargs, target=1,
                                  expert_config={"action_noise": {"std": 0.15, "phases": [second]}})
    start = int(round(noisy.info["phases"][1][1] * buttons_env.control_freq))
    assert start > 5
    # the same commands on the same states until the noisy phase begins, and not after
    assert np.array_equal(noisy.obs["eef_pose"][:start], clean.obs["eef_pose"][:start])
    n = min(len(noisy.actions), len(clean.actions))
    assert not np.allclose(noisy.obs["eef_pose"][start:n], clean.obs["eef_pose"][start:n], atol=1e-3)
    assert list(noisy.info["action_noise"]["phases"]) == [second]


def test_noise_may_name_a_press_this_episodes_count_lacks(buttons_env, buttons_expert_cfg):
    # a dataset mixes N = 1..3: naming press_2 must not stop its N = 1 episodes (no burst runs in them)
    from fmvla.tasks.registry import make_expert
    from fmvla.tasks.rollout import expert_rng

    buttons_env.reset(seed=3, target=1)
    expert = make_expert("buttons", buttons_env, expert_rng(3), buttons_expert_cfg)
    plan, before = [name for name, _ in expert.plan], expert.rng.bit_generator.state
    possible = expert.possible_phases()
    assert "press_2" in possible and "press_2" not in plan
    assert [name for name, _ in expert.plan] == plan and expert.rng.bit_generator.state == before
    assert expert.presses == 1
    ActionNoiseConfig(std=0.15, phases=("press_2",)).check_phases(possible)


@pytest.mark.parametrize("bad, where", [([], "non-empty list"), ("std=0.1", "mapping"),
                                        ([{"std": 0.1}, {"sdt": 0.1}], r"expert.action_noise\[1\]")])
def test_bad_noise_list_names_the_entry(bad, where):
    with pytest.raises(ValueError, match=where):
        noise_configs(bad)


def test_noise_processes_add_up_and_the_first_keeps_its_stream(buttons_env, buttons_env_kwargs, buttons_expert_cfg):
    # process 0 alone, then with a second process in a later phase: the same episode until that phase
    # starts (process 0's stream is the single-process one), different after it (the second one adds)
    from fmvla.tasks.registry import make_expert
    from fmvla.tasks.rollout import expert_rng

    buttons_env.reset(seed=3, target=1)
    plan = [name for name, _ in make_expert("buttons", buttons_env, expert_rng(3), buttons_expert_cfg).plan]
    second, third = plan[1], plan[2]
    kwargs = dict(task="buttons", seed=3, env_kwargs=buttons_env_kwargs, target=1)
    first_only = {"std": 0.15, "phases": [second]}
    single = record_expert_episode(buttons_env, **kwargs, expert_config={"action_noise": first_only})
    with_zero = record_expert_episode(buttons_env, **kwargs, expert_config={"action_noise": [first_only, {"std": 0.0}]})
    assert np.array_equal(with_zero.obs["eef_pose"], single.obs["eef_pose"])
    assert with_zero.info["action_noise"] == single.info["action_noise"]  # the idle process is not listed
    both = record_expert_episode(buttons_env, **kwargs, expert_config={
        "action_noise": [first_only, {"std": 0.15, "phases": [third]}]})
    start = int(round(single.info["phases"][2][1] * buttons_env.control_freq))
    assert start > int(round(single.info["phases"][1][1] * buttons_env.control_freq)) + 5
    assert np.array_equal(both.obs["eef_pose"][:start], single.obs["eef_pose"][:start])
    n = min(len(both.actions), len(single.actions))
    assert not np.allclose(both.obs["eef_pose"][start:n], single.obs["eef_pose"][start:n], atol=1e-3)
    assert [list(p["phases"]) for p in both.info["action_noise"]] == [[second], [third]]


def test_unknown_phase_in_a_noise_list_names_its_entry(buttons_env, buttons_env_kwargs):
    noise = [{"std": 0.1}, {"std": 0.1, "phases": ["reach_the_moon"]}]
    with pytest.raises(ValueError, match=r"expert.action_noise\[1\].phases.*reach_the_moon"):
        record_expert_episode(buttons_env, task="buttons", seed=3, env_kwargs=buttons_env_kwargs,
                              expert_config={"action_noise": noise}, target=1)
