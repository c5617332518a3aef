"""Rules a policy could game, driven by adversarial scripted controllers through the env API, and the
replay that rebuilds a stored episode. Each test here failed on the rules before they were tightened."""

from __future__ import annotations

import numpy as np
import pytest
import robosuite.utils.transform_utils as T

from fmvla.config import task_env_and_expert_kwargs
from fmvla.shapes import ACTION_DIM, ARMS
from fmvla.tasks.expert_base import GRIP_CLOSE, GRIP_OPEN, HandTarget, bimanual_action, hand_pos
from fmvla.tasks.registry import make_env, make_expert
from fmvla.tasks.rollout import expert_rng, record_expert_episode

# short pauses: the same rules, shorter episodes
FAST_EXPERT = {
    "buttons": {"start_delay_s": [0.2, 0.3], "hover_dwell_s": [0.3, 0.4]},
    "wipe": {"start_delay_s": [0.2, 0.3], "dwell_s": [0.3, 0.4]},
    "cups": {"start_delay_s": [0.2, 0.3]},
}


def kwargs_of(task):
    env_kwargs, expert_cfg = task_env_and_expert_kwargs(task)
    return env_kwargs, {**expert_cfg, **FAST_EXPERT[task]}


def _env_with_kwargs(task):
    env_kwargs, expert_cfg = kwargs_of(task)
    env = make_env(task, **env_kwargs)
    yield env, env_kwargs, expert_cfg
    env.close()


@pytest.fixture(scope="module")
def buttons():
    yield from _env_with_kwargs("buttons")


@pytest.fixture(scope="module")
def wipe():
    yield from _env_with_kwargs("wipe")


def start_rotations(env):
    pose = env.eef_pose()
    return T.quat2mat(pose[3:7]), T.quat2mat(pose[10:14])


def drive(env, right_of_step, left_of_step, steps):
    """Step a two-hand scripted controller; returns the number of steps taken before the env ended."""
    for k in range(steps):
        _, _, done, _ = env.step(bimanual_action(env, right_of_step(k), left_of_step(k)))
        if done:
            return k + 1
    return steps


# ----------------------------------------------------------------------------------- replay
REPLAY_STEPS = 240  # 12 s: the first contacts of every task (the press, the grasp, the first lift)


@pytest.mark.parametrize("task, seed", [("buttons", 3), ("wipe", 3), ("cups", 4)])
def test_replaying_a_demo_from_its_stored_seed_target_and_layout_rebuilds_it_exactly(task, seed):
    """Record an expert's first 12 s as a demo stores it, then rebuild it in a fresh env from the seed,
    target and layout alone and replay the stored actions (a stored layout used to skip the layout draws,
    so the initial joint noise and the sensor noise differed by 0.07-0.09 rad and newtons)."""
    env_kwargs, expert_cfg = kwargs_of(task)
    recorder = make_env(task, **env_kwargs)
    obs = recorder.reset(seed=seed)
    expert = make_expert(task, recorder, expert_rng(seed), expert_cfg)
    states, frames, actions = [], [], []
    for _ in range(REPLAY_STEPS):
        states.append(recorder.flat_state())
        frames.append({k: obs[k].copy() for k in ("joint_state", "eef_pose", "object_state")})
        actions.append(np.asarray(expert.act(), dtype=np.float32))
        obs, _, done, _ = recorder.step(actions[-1])
        if done:
            break
    target, layout = recorder.target, recorder.layout
    wrench = {arm: recorder.wrench_history(arm).copy() for arm in ARMS}
    clean = {arm: recorder.wrench_history(arm, clean=True).copy() for arm in ARMS}
    touched = max(float(np.abs(w[:, :3]).max()) for w in clean.values())
    recorder.close()

    env = make_env(task, **env_kwargs)  # a fresh env, as a user rebuilding the dataset would
    obs = env.reset(seed=seed, target=target, layout=layout)
    for t, action in enumerate(actions):
        np.testing.assert_array_equal(env.flat_state(), states[t], err_msg=f"{task} state at step {t}")
        for key, value in frames[t].items():
            np.testing.assert_array_equal(obs[key], value, err_msg=f"{task} obs {key} at step {t}")
        obs, _, _, _ = env.step(action)
    for arm in ARMS:
        np.testing.assert_array_equal(env.wrench_history(arm), wrench[arm])
        np.testing.assert_array_equal(env.wrench_history(arm, clean=True), clean[arm])
    assert touched > 3.0  # the replayed stretch has contact in it, not only free motion
    env.close()


# ----------------------------------------------------------------------------------- stillness
def test_a_creeping_hand_is_not_still(buttons):
    """1.4 cm/s with the gripper open passed the old 2 cm/s rule: the episode ended as a success while
    the hand was still moving. Now it ends only once the hand has stopped."""
    env, env_kwargs, expert_cfg = buttons
    env.reset(seed=12, target=1)
    expert = make_expert("buttons", env, expert_rng(12), expert_cfg)
    done = False
    while expert.phase_name != "open" or env.gripper_openings()[0] < 0.95:
        _, _, done, _ = env.step(expert.act())
        assert not done
    right_rot, left_rot = start_rotations(env)
    start = hand_pos(env, "right")
    left = HandTarget(hand_pos(env, "left"), left_rot, GRIP_OPEN)
    creep_s, speed = 5.0, 0.015
    # a goal sliding at 1.5 cm/s along -y: the hand follows it, at 0.5-2 cm/s depending on the arm's pose
    taken = drive(env, lambda k: HandTarget(start - (0.0, speed * (k + 1) / env.control_freq, 0.0), right_rot,
                                            GRIP_OPEN, max_speed=1.0),
                  lambda k: left, int(creep_s * env.control_freq))
    moved = np.linalg.norm(hand_pos(env, "right") - start)
    assert 0.005 < moved / creep_s < 0.02, moved / creep_s  # slower than the old 2 cm/s "still"
    assert taken == int(creep_s * env.control_freq) and env.outcome is None  # creeping: not finished
    hold = hand_pos(env, "right")
    taken = drive(env, lambda k: HandTarget(hold, right_rot, GRIP_OPEN), lambda k: left, 5 * env.control_freq)
    assert env.outcome == (True, None)  # stopped: finished, once the still window has passed
    # the window may open on the last creeping step (0.75 mm a step, inside still_radius), not earlier
    assert taken >= env.still_duration_s * env.control_freq - 1


# ----------------------------------------------------------------------------------- buttons
def test_a_press_with_the_left_arm_is_not_a_click_of_the_task(buttons):
    """The task presses with the right hand. A left-arm press plus a close/open of the right gripper
    used to be a success."""
    env, *_ = buttons
    env.reset(seed=13, target=1, layout={"button_pos": [0.0, -0.18, 0.8]})
    right_rot, left_rot = start_rotations(env)
    right_home = hand_pos(env, "right")
    cap = env.cap_top()
    drive(env, lambda k: HandTarget(right_home, right_rot, GRIP_CLOSE if k < 15 else GRIP_OPEN),
          lambda k: HandTarget(hand_pos(env, "left"), left_rot, GRIP_CLOSE), 30)
    assert env.outcome is None
    # the left hand to above the cap, then down through the click depth
    drive(env, lambda k: HandTarget(right_home, right_rot, GRIP_OPEN),
          lambda k: HandTarget(cap + (0.0, 0.0, 0.03), left_rot, GRIP_CLOSE), 200)
    assert np.linalg.norm(hand_pos(env, "left") - (cap + (0.0, 0.0, 0.03))) < 0.01
    drive(env, lambda k: HandTarget(right_home, right_rot, GRIP_OPEN),
          lambda k: HandTarget(cap - (0.0, 0.0, 0.03), left_rot, GRIP_CLOSE, max_speed=0.1), 60)
    assert env.max_depth >= env.click_depth  # the cap was pressed past the click...
    assert env.click_times == [] and env.other_clicks == 1  # ...but not by the pressing hand
    assert env.outcome == (False, "wrong_hand") and env.done


def test_the_expert_presses_from_just_above_the_cap(buttons):
    """Each press moves the hand ~1-2 cm, as a finger presses a real button (it was ~7.5 cm, so the joint
    history counted presses as well as the wrench did)."""
    env, env_kwargs, expert_cfg = buttons
    ep = record_expert_episode(env, task="buttons", seed=14, target=3, env_kwargs=env_kwargs, expert_config=expert_cfg)
    assert ep.success, ep.failure_reason
    starts = dict(ep.info["phases"])
    times = ep.obs["time"]
    z = ep.obs["eef_pose"][:, 2]
    travels = []
    for i in range(3):
        hover = z[np.searchsorted(times, starts[f"press_{i}"])]
        during = (times >= starts[f"press_{i}"]) & (times < starts[f"lift_{i}"])
        travels.append(hover - z[during].min())
    assert all(0.008 < t < 0.025 for t in travels), travels


def test_a_hard_push_stops_at_the_end_stop_and_trips_the_force_limit(buttons):
    env, env_kwargs, _ = buttons
    for limit in (None, 70.0):
        env.force_limit = limit
        env.reset(seed=15, target=1)
        right_rot, left_rot = start_rotations(env)
        left = HandTarget(hand_pos(env, "left"), left_rot)
        above = HandTarget(env.cap_top() + (0.0, 0.0, 0.02), right_rot, GRIP_CLOSE)
        for _ in range(50):
            env.step(bimanual_action(env, above, left))
        for _ in range(60):  # full-scale "down" commands on the cap
            action = bimanual_action(env, above, left)
            action[2] = -1.0
            _, _, done, _ = env.step(action)
            if done:
                break
        if limit is None:
            assert env.peak_force["right"] > 100.0 and env.outcome is None  # hundreds of newtons held...
            assert env.max_depth < 0.0166  # ...and the cap stops within half a millimetre of its 16 mm travel
        else:
            assert env.outcome == (False, "force_limit") and env.peak_force["right"] > limit
    env.force_limit = env_kwargs["force_limit"]


# ----------------------------------------------------------------------------------- wrench
def test_the_hand_weight_is_tared_at_any_orientation(buttons_env_kwargs):
    env = make_env("buttons", **{**buttons_env_kwargs, "wrench_noise": {
        "force_white_std": 0, "torque_white_std": 0, "force_bias_std": 0, "torque_bias_std": 0}})
    env.reset(seed=16)
    weight = 9.81 * env.sim.model.body_subtreemass[env._sensor_site["right"][1]]
    assert 4.0 < weight < 6.0  # the Panda hand below the sensor (~0.5 kg)

    def at_rest():
        forces = {arm: np.linalg.norm(env.wrench_history(arm)[-1, :3]) for arm in ARMS}
        raw = {arm: np.linalg.norm(env.wrench_history(arm, tool_weight=True)[-1, :3]) for arm in ARMS}
        return forces, raw

    for _ in range(30):
        env.step(np.zeros(ACTION_DIM))
    forces, raw = at_rest()
    assert max(forces.values()) < 0.3 and all(abs(f - weight) < 0.5 for f in raw.values()), (forces, raw)
    first_raw = env.wrench_history("right", tool_weight=True)[-1, :3].copy()
    turn = np.zeros(ACTION_DIM)
    turn[3] = 0.5  # roll the right hand ~0.8 rad
    for _ in range(8):
        env.step(turn)
    for _ in range(40):
        env.step(np.zeros(ACTION_DIM))
    forces, _ = at_rest()
    turned_raw = env.wrench_history("right", tool_weight=True)[-1, :3]
    assert np.linalg.norm(turned_raw - first_raw) > 2.0  # the weight now pulls along other sensor axes
    assert forces["right"] < 0.3, forces
    env.close()
    off = make_env("buttons", **{**buttons_env_kwargs, "gravity_compensation": False})
    off.reset(seed=16)
    for _ in range(30):
        off.step(np.zeros(ACTION_DIM))
    assert abs(np.linalg.norm(off.wrench_history("right", clean=True)[-1, :3]) - weight) < 0.5
    off.close()


# ----------------------------------------------------------------------------------- wipe
def test_letting_the_sponge_go_outside_the_bowl_after_the_last_round_fails(wipe):
    env, _, expert_cfg = wipe
    env.reset(seed=17, target=1)
    expert = make_expert("wipe", env, expert_rng(17), expert_cfg)
    tail = next(i for i, (name, _) in enumerate(expert.plan) if name == "to_centre")
    expert.plan[tail:] = [
        ("up", expert._goto_relative((0.0, 0.0, 0.08), tol=0.01)),
        ("away", expert._goto_relative((0.0, -0.25, 0.0), tol=0.01)),
        ("release", expert._set_grip(GRIP_OPEN)),
        ("retreat", expert._goto_relative((0.0, 0.0, 0.06), tol=0.005)),
    ]
    done = False
    while not done:
        _, _, done, _ = env.step(expert.act())
    assert len(env.round_times) == 1  # the round was done...
    assert env.outcome == (False, "sponge_dropped")  # ...but the sponge was let go off the bowl
    assert np.linalg.norm(env.sponge_pos()[:2] - env.bowl_center()[:2]) > env.bowl.rim_radius


def test_a_missed_ending_after_the_last_round_is_named(wipe):
    """After the right count, the trial record says which part of the ending did not come: the sponge still
    in the hand, or a robot that never stood still for the rule's 3 s (and how long it managed)."""
    env, _, expert_cfg = wipe
    env.reset(seed=20, target=1)
    expert = make_expert("wipe", env, expert_rng(20), expert_cfg)
    release = next(i for i, (name, _) in enumerate(expert.plan) if name == "release")
    ending = expert.plan[release:]
    expert.plan[release:] = [("hold", expert._wait(40))]  # keep the sponge after the round
    while not expert.finished:
        env.step(expert.act())
    assert len(env.round_times) == 1 and env.welded and env.outcome is None
    assert env.failure_detail() == "sponge held after the last round"
    assert env.longest_still_s == 0.0  # a closed gripper never counts towards the still rule
    expert.plan += ending[:1] + [(f"bob{i}", expert._goto_relative((0.0, 0.0, 0.02 * (-1) ** i), tol=0.005))
                                 for i in range(6)]  # let go, then keep moving
    while not expert.finished:
        env.step(expert.act())
    assert not env.welded and env.outcome is None
    assert env.failure_detail() == "not still after the last round"
    assert 0.0 < env.longest_still_s < env.still_duration_s
    done = False
    while not done:  # holding still ends it, the env's success
        _, _, done, _ = env.step(expert.act())
    assert env.outcome == (True, None) and env.longest_still_s >= env.still_duration_s
    assert env.failure_detail() is None  # a success has nothing to add


def test_a_closed_empty_gripper_pushing_the_sponge_does_not_pick_it_up(wipe):
    env, _, expert_cfg = wipe
    env.reset(seed=18, target=1)
    expert = make_expert("wipe", env, expert_rng(18), expert_cfg)
    names = [name for name, _ in expert.plan]
    plan = dict(expert.plan)
    # close first, then come down on the sponge with the fingers shut and push, then lift
    expert.plan[: names.index("to_bowl")] = [(n, plan[n]) for n in ("start", "to_sponge", "close", "descend", "lift")]
    table_z = env.sponge_pos()[2]
    done, pushed = False, False
    while not done and expert.phase_name != "to_bowl":
        _, _, done, _ = env.step(expert.act())
        pushed |= expert.phase_name == "descend" and env.sponge_grasped()
        assert not env.welded
    assert pushed  # both pads touched the sponge while the closed hand pressed on it
    assert env.gripper_openings()[0] < 0.3  # the fingers were shut, not around the sponge
    assert not env.welded and env.failure_detail() == "sponge never grasped"
    assert env.sponge_pos()[2] < table_z + 0.01  # the sponge stayed on the table


def test_geoms_touch_agrees_with_the_contact_list_pair_by_pair(wipe):
    """The events' contact test on masks against a plain reading of MuJoCo's contact list, at a real state."""
    env, _, _ = wipe
    env.reset(seed=19, target=1)
    for _ in range(3):
        env.step(np.zeros(ACTION_DIM))
    data, ngeom = env.sim.data, env.sim.model.ngeom
    pairs = {(int(data.contact.geom1[i]), int(data.contact.geom2[i])) for i in range(data.ncon)}
    assert pairs  # the sponge and the bowl rest on the table

    def reference(a, b):
        return any((g1 in a and g2 in b) or (g2 in a and g1 in b) for g1, g2 in pairs)

    rng = np.random.default_rng(0)
    sets = [{g1} for g1, _ in pairs] + [{g2} for _, g2 in pairs]
    sets += [set(rng.choice(ngeom, size=k, replace=False).tolist()) for k in (1, 3, 10, 30) for _ in range(5)]
    outcomes = set()
    for a in sets:
        for b in sets:
            touch = env.geoms_touch(env.geom_mask(sorted(a)), env.geom_mask(sorted(b)))
            assert touch == reference(a, b), (sorted(a), sorted(b))
            outcomes.add(touch)
    assert outcomes == {True, False}
    assert not env.sponge_touches_bowl()  # the sponge lies beside the bowl
