"""The cups task: real MuJoCo physics, the scripted expert, event rules and the hidden-state property."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.shapes import ACTION_DIM, JOINT_STATE_DIM
from fmvla.tasks.cups import CUP_NAMES, INSTRUCTION, KNOB_WIDTH
from fmvla.tasks.registry import make_env, make_expert
from fmvla.tasks.rollout import expert_rng, record_expert_episode

CAMS = ("head", "right_wrist", "left_wrist")


@pytest.fixture(scope="module")
def cups_kwargs():
    from fmvla.config import task_env_and_expert_kwargs

    return task_env_and_expert_kwargs("cups")


@pytest.fixture(scope="module")
def cups_env(cups_kwargs):
    env = make_env("cups", **cups_kwargs[0])
    yield env
    env.close()


@pytest.fixture(scope="module")
def render_env(cups_kwargs):
    env = make_env("cups", **{**cups_kwargs[0], "render": True})
    yield env
    env.close()


def test_without_the_option_the_block_is_never_observed_as_before(cups_kwargs):
    # data and checkpoints from before the block became observable keep their 14-value object_state
    env = make_env("cups", **{**cups_kwargs[0], "observe_uncovered_block": False})
    try:
        obs = env.reset(seed=3)
        env.sim.data.set_joint_qpos(env.block.joints[0], np.array([0.3, 0.3, 0.9, 1, 0, 0, 0]))
        env.sim.forward()
        assert obs["object_state"].shape == (14,) and env.visible_object_state().shape == (14,)
        assert not env.block_covered()
    finally:
        env.close()


def run_expert(env, cups_kwargs, seed, target, **overrides):
    env_kwargs, expert_cfg = cups_kwargs
    return record_expert_episode(env, task="cups", seed=seed, env_kwargs=env_kwargs, target=target,
                                 expert_config={**expert_cfg, **overrides})


def test_reset_and_step_hide_the_block_under_its_cup_and_show_it_uncovered(cups_env):
    env = cups_env
    obs = env.reset(seed=3)
    assert obs["joint_state"].shape == (JOINT_STATE_DIM,) and obs["eef_pose"].shape == (14,)
    assert obs["object_state"].shape == (21,)  # front cup, back cup, block x (pos 3 + quat 4)
    assert obs["instruction"] == INSTRUCTION == "Find the block under the cup and pick it up with left hand."
    for _ in range(3):
        obs, _, done, info = env.step(np.zeros(ACTION_DIM))
        assert not done and info["events"] == {"lift": 0, "grasp": 0, "return": 0}
    state = obs["object_state"]
    np.testing.assert_allclose(state[0:3], env.cup_pos(0), atol=1e-5)
    np.testing.assert_allclose(state[7:10], env.cup_pos(1), atol=1e-5)
    assert state[0] < state[7]  # front = closer to the robot (smaller x)
    # The block lies under the target cup, where nothing of it is observed; moving it under the cup
    # changes nothing observed, and once out from under the cup it is seen where it is.
    assert np.linalg.norm(env.block_pos()[:2] - env.cup_pos(env.target)[:2]) < 0.005
    assert env.block_covered() and not state[14:].any()
    x, y, z = env.block_pos()
    env.sim.data.set_joint_qpos(env.block.joints[0], np.array([x + 0.01, y, z, 1, 0, 0, 0]))
    env.sim.forward()
    np.testing.assert_allclose(env.visible_object_state(), state, atol=1e-5)
    env.sim.data.set_joint_qpos(env.block.joints[0], np.array([0.3, 0.3, 0.9, 1, 0, 0, 0]))
    env.sim.forward()
    seen = env.visible_object_state()
    np.testing.assert_allclose(seen[:14], state[:14], atol=1e-5)
    np.testing.assert_allclose(seen[14:17], [0.3, 0.3, 0.9], atol=1e-6)


def test_targets_are_balanced_and_layouts_in_range(cups_env):
    env = cups_env
    targets = []
    for seed in range(16):
        layout = env._sample_layout(np.random.default_rng(seed))  # cheap: no reset needed
        (fx, fy), (bx, by) = layout["cups"]
        assert env.front_x_range[0] <= fx <= env.front_x_range[1]
        assert env.spacing_range[0] <= bx - fx <= env.spacing_range[1]
        targets.append(env._sample_target(np.random.default_rng(seed)))
    assert 0 < sum(targets) < len(targets)


@pytest.mark.parametrize("bad, error", [({"spacing_range": [0.05, 0.1]}, "spacing_range"),
                                        ({"block_offset": 0.02}, "block_offset"),
                                        ({"knob_length": 0.1}, "knob_length"),
                                        ({"knob_length": 0.01}, "knob_length")])
def test_bad_options_name_the_field(cups_kwargs, bad, error):
    with pytest.raises(ValueError, match=error):
        make_env("cups", **{**cups_kwargs[0], **bad})


@pytest.mark.parametrize("target, seed", [(0, 101), (1, 102)])
def test_expert_finds_the_block_and_succeeds(cups_env, cups_kwargs, target, seed):
    ep = run_expert(cups_env, cups_kwargs, seed, target)
    assert ep.success, ep.failure_reason
    assert cups_env.failure_detail() is None
    assert cups_env.cup_lifts == ([1, 0] if target == 0 else [1, 1])  # front first; each cup once
    assert ep.events["grasp"][-1] == 1 and ep.events["return"][-1] == target + 1
    assert ep.event_times["grasp"][0] < ep.event_times["return"][-1]  # block held before the last cup goes back
    assert cups_env.block_held() and ep.obs["joint_state"][-1, 14] > 0.8  # left holds it, right gripper open
    # Both cups stand where they stood; the block, hidden at the start, is seen in the left hand at the end.
    np.testing.assert_allclose(ep.obs["object_state"][-1][:14], ep.obs["object_state"][0][:14], atol=0.01)
    assert not ep.obs["object_state"][0][14:].any()
    np.testing.assert_allclose(ep.obs["object_state"][-1][14:17], cups_env.block_pos(), atol=0.01)


def test_knob_length_lengthens_both_knobs_along_y_only(cups_env, cups_kwargs):
    long_env = make_env("cups", **{**cups_kwargs[0], "knob_length": 0.06})
    try:
        for env, half_y in ((cups_env, KNOB_WIDTH / 2), (long_env, 0.03)):
            model = env.sim.model
            for name in CUP_NAMES:  # the collision geom and its visual copy
                for geom in (f"cup_{name}_knob", f"cup_{name}_knob_visual"):
                    np.testing.assert_allclose(model.geom_size[model.geom_name2id(geom)], [KNOB_WIDTH / 2, half_y, 0.015])
        # the longer knob is real material: the cup weighs what the extra 2.4 x 3.6 x 3 cm of it (1200 kg/m3) add
        extra = [long_env.sim.model.body_mass[long_env._cup_bodies[i]] - cups_env.sim.model.body_mass[cups_env._cup_bodies[i]]
                 for i in range(2)]
        np.testing.assert_allclose(extra, 1200 * KNOB_WIDTH * 0.036 * 0.03, rtol=1e-3)
    finally:
        long_env.close()


def test_a_grasp_2cm_off_the_knob_drops_the_cup_unless_the_knob_is_longer(cups_env, cups_kwargs):
    # the expert's grasp pose moved 2 cm along y (across the fingers): the square knob slips out on the way
    # (experiments/cups_knob_tolerance.py: 1.5 cm still holds), a 6 cm knob holds it and the episode succeeds
    off = run_expert(cups_env, cups_kwargs, 101, 0, grasp_offset=[0.0, 0.02, 0.0])
    assert not off.success and off.failure_reason == "dropped"
    long_env = make_env("cups", **{**cups_kwargs[0], "knob_length": 0.06})
    try:
        long_kwargs = ({**cups_kwargs[0], "knob_length": 0.06}, cups_kwargs[1])
        assert run_expert(long_env, long_kwargs, 101, 0, grasp_offset=[0.0, 0.02, 0.0]).success
    finally:
        long_env.close()


def test_lifting_a_cup_twice_is_a_reinspection_and_ends_at_once(cups_env, cups_kwargs):
    ep = run_expert(cups_env, cups_kwargs, 103, 1, reinspect_front=True)
    assert not ep.success and ep.failure_reason == "re-inspection"
    assert cups_env.failure_detail() is None  # the reason says it
    assert cups_env.cup_lifts == [2, 0] and len(ep.event_times["lift"]) == 2
    assert ep.info["duration_s"] < ep.event_times["lift"][-1] + 0.1


def test_a_cup_that_falls_is_dropped(cups_env):
    env = cups_env
    env.reset(seed=4)
    x, y, z = env.cup_pos(0)
    env.sim.data.set_joint_qpos(env.cups[0].joints[0], np.array([x, y, z + 0.06, 1, 0, 0, 0]))  # let go mid-air
    env.sim.forward()
    done, info = False, {}
    for _ in range(20):
        _, _, done, info = env.step(np.zeros(ACTION_DIM))
        if done:
            break
    assert done and info["failure_reason"] == "dropped" and env.dropped == "cup_front"
    assert env.failure_detail() == "cup_front fell"  # what the trial record adds to "dropped"
    assert info["events"]["lift"] == 1 and info["events"]["return"] == 0  # a fall is no return


def test_block_is_invisible_while_covered_and_visible_once_uncovered(render_env):
    env = render_env
    env.reset(seed=5, target=0)
    model = env.sim.model
    original = model.geom_rgba.copy()
    model.geom_rgba[model.geom_bodyid == env._block_body] = (0.0, 1.0, 0.0, 1.0)  # no other green in the scene

    def green_pixels():
        counts = []
        for cam in CAMS:
            img = env.render_view(cam).astype(int)
            counts.append(int(np.sum((img[..., 1] > 120) & (img[..., 0] < 90) & (img[..., 2] < 90))))
        return counts

    try:
        env.step(np.zeros(ACTION_DIM))
        assert green_pixels() == [0, 0, 0]
        x, y, z = env.cup_pos(0)  # lift the cup aside (set directly: only the view matters here)
        env.sim.data.set_joint_qpos(env.cups[0].joints[0], np.array([x, y - 0.2, z + 0.1, 1, 0, 0, 0]))
        env.sim.forward()
        assert sum(green_pixels()[:2]) > 0  # seen from the head and/or the right wrist
    finally:
        model.geom_rgba[:] = original


def test_hover_looks_the_same_before_and_after_the_front_cup_but_wrench_differs(render_env, cups_kwargs):
    """The non-Markovian property: at the hover above the front cup, images, visible state and joint
    state do not tell whether the front cup was already lifted; the wrench history does."""
    env = render_env
    env.reset(seed=11, target=1)
    expert = make_expert("cups", env, expert_rng(11), {**cups_kwargs[1], "hover_dwell_s": [0.8, 1.0]})
    snapshots = {}
    while "dwell_1" not in snapshots or expert.phase_name == "dwell_1":
        action = expert.act()
        phase = expert.phase_name
        obs, _, done, _ = env.step(action)
        assert not done
        if phase in ("dwell_0", "dwell_1"):
            snapshots[phase] = (obs, env.wrench_history("right", clean=True).copy())  # keeps the last one
    (before, hist0), (after, hist1) = snapshots["dwell_0"], snapshots["dwell_1"]
    assert env.cup_lifts == [1, 0] and len(env.return_times) == 1
    np.testing.assert_allclose(after["object_state"], before["object_state"], atol=0.01)
    np.testing.assert_allclose(after["eef_pose"][:3], before["eef_pose"][:3], atol=0.004)
    np.testing.assert_allclose(after["joint_state"], before["joint_state"], atol=0.03)
    for cam in CAMS:
        diff = np.abs(after[f"{cam}_rgb"].astype(int) - before[f"{cam}_rgb"].astype(int)).mean()
        assert diff < 2.0, (cam, diff)
    # The history does differ: holding the cup (~0.16 kg) loads the right wrist by ~1.5 N for seconds.
    def sustained_load(hist):
        norm = np.linalg.norm(hist[:, :3], axis=1)
        rest = norm[-1]  # at the hover, gripper open, arm still
        window = 50  # 0.5 s at 100 Hz: longer than any acceleration transient of the free hand
        medians = [np.median(norm[i:i + window]) for i in range(0, len(norm) - window, 10)]
        return max(abs(m - rest) for m in medians)
    assert sustained_load(hist0) < 0.6
    assert sustained_load(hist1) > 1.2


def test_noise_phases_may_name_either_cups_branch_and_listing_them_draws_nothing(cups_env, cups_kwargs):
    from fmvla.tasks.demo_noise import ActionNoiseConfig

    cups_env.reset(seed=5, target=0)
    expert = make_expert("cups", cups_env, expert_rng(5), cups_kwargs[1])
    own_phases = [name for name, _ in expert.plan]
    before = expert.rng.bit_generator.state
    possible = expert.possible_phases()
    assert expert.rng.bit_generator.state == before  # this episode's draws are unchanged by the listing
    assert [name for name, _ in expert.plan] == own_phases
    assert "descend_back" not in own_phases and {"descend_front", "descend_back", "to_back"} <= set(possible)
    assert set(own_phases) <= set(possible)
    # a DART config that perturbs both reaches is valid for a front-target episode; a typo still is not
    ActionNoiseConfig(std=0.3, phases=("to_hover", "descend_front", "to_back", "descend_back")).check_phases(possible)
    with pytest.raises(ValueError, match="descend_bakc"):
        ActionNoiseConfig(std=0.3, phases=("descend_bakc",)).check_phases(possible)


def _hold_from_phase_until_done(env, seed, target, phase):
    """The expert drives to the start of `phase`; from there its hands hold their targets until the env ends."""
    env.reset(seed=seed, target=target)
    expert = make_expert("cups", env, expert_rng(seed))
    done = False
    while not done and expert.phase_name != phase:
        _, _, done, _ = env.step(expert.act())
    assert not done, f"the episode ended before the expert's {phase!r}"
    info = {}
    while not done:
        _, _, done, info = env.step(expert.hold_action())
    return info


def test_a_timeout_names_the_stage_it_stopped_at(cups_kwargs):
    # the trial record's detail: where a timed-out policy stopped, e.g. above the front cup it already put back
    env = make_env("cups", **{**cups_kwargs[0], "horizon_s": 2.0})
    try:
        env.reset(seed=6)
        done, info = False, {}
        while not done:
            _, _, done, info = env.step(np.zeros(ACTION_DIM))
        assert info["failure_reason"] == "timeout" and env.failure_detail() == "no cup lifted"
    finally:
        env.close()
    env = make_env("cups", **{**cups_kwargs[0], "horizon_s": 40.0})
    try:
        info = _hold_from_phase_until_done(env, 7, 1, "to_back")  # the front cup lifted and put back
        assert info["failure_reason"] == "timeout" and info["events"]["return"] == 1
        assert env.failure_detail() == "back cup never lifted"
        info = _hold_from_phase_until_done(env, 8, 0, "left_to_block")  # the front cup held aside
        assert info["failure_reason"] == "timeout" and info["events"]["lift"] == 1
        assert env.failure_detail() == "block never grasped"
    finally:
        env.close()
