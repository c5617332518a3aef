"""The bimanual base env and the buttons task: real MuJoCo physics, the scripted expert, event rules."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.shapes import ACTION_DIM, JOINT_STATE_DIM
from fmvla.tasks.buttons import button_instruction
from fmvla.tasks.registry import make_env
from fmvla.tasks.rollout import record_expert_episode


def run_expert(env, env_kwargs, seed, target, **expert_overrides):
    return record_expert_episode(env, task="buttons", seed=seed, env_kwargs=env_kwargs, target=target,
                                 expert_config=expert_overrides or None)


def test_reset_and_step_give_documented_observations(buttons_env):
    obs = buttons_env.reset(seed=3)
    assert obs["joint_state"].shape == (JOINT_STATE_DIM,)
    assert obs["eef_pose"].shape == (14,)
    assert obs["object_state"].shape == (7,)
    assert obs["instruction"] == button_instruction(buttons_env.target)
    assert obs["wrench_new"]["right"].shape == (1, 6) and obs["wrench_new"]["left"].shape == (1, 6)
    assert not any(k.endswith("_rgb") for k in obs)  # rendering off by default: the fast path
    for step in range(1, 4):
        obs, reward, done, info = buttons_env.step(np.zeros(ACTION_DIM))
        assert obs["time"] == pytest.approx(0.05 * step)
        assert obs["wrench_new"]["right"].shape == (5, 6)
        assert not done and info["events"] == {"click": 0}
    # Hidden internals never leak into the observation: the button pose is all that is visible.
    button = buttons_env.sim.data.body_xpos[buttons_env._button_body]
    np.testing.assert_allclose(obs["object_state"][:3], button, atol=1e-6)


def test_instructions_are_the_papers():
    assert [button_instruction(n) for n in (1, 2, 3)] == [
        "Press the blue button once.", "Press the blue button twice.", "Press the blue button three times."]


@pytest.mark.parametrize("bad, error", [
    ({"control_freq": 30}, "control_freq"),
    ({"cameras": ["top"]}, "cameras"),
    ({"wrench_noise": {"force_std": 1.0}}, "wrench_noise"),
    ({"targets": [4]}, "targets"),
    ({"render_geoms": "wireframe"}, "render_geoms"),
])
def test_bad_options_name_the_field(buttons_env_kwargs, bad, error):
    with pytest.raises(ValueError, match=error):
        make_env("buttons", **{**buttons_env_kwargs, **bad})
    with pytest.raises(TypeError, match="unknown env options"):
        make_env("buttons", **buttons_env_kwargs, colour="red")


def test_wrench_is_sampled_at_exactly_100hz_and_aligned_to_steps(buttons_env):
    env = buttons_env
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    steps = 12
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-0.5, 0.5, ACTION_DIM))
    clean = env.wrench_history("right", clean=True)
    assert clean.shape == (1 + 5 * steps, 6)
    np.testing.assert_allclose(np.diff(env.wrench_times()), 0.01, atol=1e-12)
    assert obs["wrench_index"] == 5 * steps and env.wrench_times()[-1] == pytest.approx(obs["time"])
    # The newest sample is the sensor reading of exactly the observed state (the tared hand weight added
    # back gives MuJoCo's raw reading).
    last = env.wrench_history("right", clean=True, tool_weight=True)[-1].copy()
    env.set_flat_state(env.flat_state())
    data = env.sim.data.sensordata
    f, t = env._sensor_slices["right"]
    np.testing.assert_allclose(last, np.concatenate([data[f], data[t]]), rtol=1e-5, atol=1e-5)
    # The recorded stream is noisy (white + drifting bias), the clean stream is MuJoCo's reading.
    noise = env.wrench_history("right") - clean
    assert 0.05 < np.diff(noise[:, 0]).std() / np.sqrt(2) < 0.5  # white force noise ~0.15 N


def test_noise_free_config_records_the_clean_stream(buttons_env_kwargs):
    env = make_env("buttons", **{**buttons_env_kwargs, "wrench_noise": {
        "force_white_std": 0, "torque_white_std": 0, "force_bias_std": 0, "torque_bias_std": 0}})
    env.reset(seed=1)
    for _ in range(3):
        env.step(np.zeros(ACTION_DIM))
    np.testing.assert_array_equal(env.wrench_history("left"), env.wrench_history("left", clean=True))
    env.close()


@pytest.mark.parametrize("target", [1, 2, 3])
def test_expert_presses_exactly_n_times_and_succeeds(buttons_env, buttons_env_kwargs, target):
    ep = run_expert(buttons_env, buttons_env_kwargs, seed=100 + target, target=target)
    assert ep.success, ep.failure_reason
    assert ep.events["click"][-1] <= target and len(ep.event_times["click"]) == target
    if target >= 2:  # a double press counts two separate clicks, not one long one
        assert np.diff(ep.event_times["click"]).min() > 0.3
    # Success needs the gripper open and the arm still at the end.
    assert ep.obs["joint_state"][-1, 14] > 0.8
    # The hands keep their start orientation: rotation commands stay small corrections (a canonical
    # "down" target used to turn the right hand ~90 degrees in the first second, saturating rz at -1).
    rot = np.abs(ep.actions[:, [3, 4, 5, 10, 11, 12]])
    assert rot.max() < 0.1, rot.max(axis=0)


def test_soft_tap_is_not_counted(buttons_env, buttons_env_kwargs):
    # a slow, shallow press: the hand overshoots the commanded depth by a few mm at fast descents
    ep = run_expert(buttons_env, buttons_env_kwargs, seed=7, target=1, press_depth=0.004, hold_s=[0.2, 0.3],
                    descent_speed=[0.05, 0.06])
    assert buttons_env.max_depth > 0.004  # the cap really moved...
    assert len(ep.event_times["click"]) == 0  # ...but never past the click depth
    assert not ep.success and ep.failure_reason == "undercount"
    assert buttons_env.short_presses == 1 and buttons_env.failure_detail() == "a press stopped short of the click"


def test_a_button_never_pushed_is_named_and_full_presses_are_not_short(buttons_env, buttons_env_kwargs):
    buttons_env.reset(seed=3)
    for _ in range(5):
        buttons_env.step(np.zeros(ACTION_DIM))
    assert buttons_env.max_depth <= 0.003 and buttons_env.failure_detail() == "button never pressed"
    ep = run_expert(buttons_env, buttons_env_kwargs, seed=9, target=2, presses=3)  # every press clicks
    assert ep.failure_reason == "overcount" and buttons_env.short_presses == 0
    assert buttons_env.failure_detail() is None


def test_overcount_fails_with_its_reason_and_ends_early(buttons_env, buttons_env_kwargs):
    ep = run_expert(buttons_env, buttons_env_kwargs, seed=8, target=1, presses=2)
    assert not ep.success and ep.failure_reason == "overcount"
    assert len(ep.event_times["click"]) == 2
    assert ep.info["duration_s"] < ep.event_times["click"][-1] + 0.2  # stopped at the extra click


def test_hover_looks_the_same_after_0_1_2_presses_but_wrench_history_differs(buttons_env_kwargs):
    """The non-Markovian property: at the hover, images, visible state and joint state do not tell how
    many presses were made; the wrench history does."""
    from fmvla.tasks.registry import make_expert
    from fmvla.tasks.rollout import expert_rng

    env = make_env("buttons", **{**buttons_env_kwargs, "render": True})
    env.reset(seed=11, target=3)
    expert = make_expert("buttons", env, expert_rng(11), {"hover_dwell_s": [1.0, 1.2]})
    snapshots = {}
    done = False
    while not done:
        action = expert.act()
        phase = expert.phase_name
        if phase.startswith("dwell_") and phase[6:].isdigit():
            snapshots[int(phase[6:])] = None  # overwritten each dwell step: keeps the last one
        obs, _, done, _ = env.step(action)
        if phase.startswith("dwell_") and phase[6:].isdigit():
            snapshots[int(phase[6:])] = (obs, len(env.click_times), env.wrench_history("right", clean=True).copy())
    assert env.outcome == (True, None)
    hover = [snapshots[i] for i in range(3)]
    assert [clicks for _, clicks, _ in hover] == [0, 1, 2]
    base = hover[0][0]
    for obs, _, _ in hover[1:]:
        np.testing.assert_allclose(obs["object_state"], base["object_state"], atol=1e-6)
        np.testing.assert_allclose(obs["eef_pose"][:3], base["eef_pose"][:3], atol=0.003)
        np.testing.assert_allclose(obs["joint_state"], base["joint_state"], atol=0.02)
        for cam in ("head", "right_wrist", "left_wrist"):
            diff = np.abs(obs[f"{cam}_rgb"].astype(int) - base[f"{cam}_rgb"].astype(int)).mean()
            assert diff < 2.0, (cam, diff)
    # Wrench history: one push along the sensor's z axis per press so far (5 N above the resting reading).
    peaks = []
    for _, _, hist in hover:
        above = hist[:, 2] - np.median(hist[:, 2]) > 5.0
        peaks.append(int(np.sum(above[1:] & ~above[:-1])))
    assert peaks == [0, 1, 2]
    env.close()


def test_tap_demos_tap_short_of_the_click_and_then_press(buttons_env, buttons_env_kwargs):
    ep = run_expert(buttons_env, buttons_env_kwargs, seed=11, target=2, tap_share=1.0)
    assert ep.success, ep.failure_reason
    assert len(ep.event_times["click"]) == 2 and buttons_env.short_presses == 2  # a tap before each press
    assert buttons_env.trial_counts() == {"short_presses": 2}  # what an evaluation's trial record keeps
    phases = [name for name, _start in ep.info["phases"]]
    assert phases.index("tap_0") < phases.index("press_0") < phases.index("tap_1") < phases.index("press_1")
    with pytest.raises(ValueError, match="expert.tap_depth: a tap must stay below the click depth"):
        run_expert(buttons_env, buttons_env_kwargs, seed=11, target=1, tap_share=0.5, tap_depth=[0.004, 0.010])
    with pytest.raises(ValueError, match=r"expert.tap_share: a chance per press in \[0, 1\]"):
        run_expert(buttons_env, buttons_env_kwargs, seed=11, target=1, tap_share=1.5)
