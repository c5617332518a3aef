"""Action representations: a goal chunk (chunk_relative, chunk_absolute, either half of chunk_dual) turns back
into the recorded env actions on the recorded states, in the dataset and through the online policy's conversion."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.data import store
from fmvla.data.action_repr import (
    POS_SCALE,
    check_action_repr,
    chunk_motion,
    chunk_origin,
    commanded_goals,
    goal_chunk_target,
    hand_positions,
    select_dual,
    to_env_action,
    to_goal_chunk,
)
from fmvla.data.vla_dataset import VLAWindowDataset, WindowConfig, fit_vla_normalizers


@pytest.mark.parametrize("action_repr", ["chunk_relative", "chunk_absolute"])
def test_a_chunk_round_trips_to_the_recorded_actions(tiny_dataset, action_repr):
    ep = store.read_episode(tiny_dataset[0], 0, load_images=False)
    hands = hand_positions(ep.obs["eef_pose"])
    goals = commanded_goals(ep.actions, hands)
    H = 30
    t = len(ep.actions) // 2 - H  # mid-episode: the hand is moving
    origin = chunk_origin(action_repr, hands[t])
    chunk = to_goal_chunk(ep.actions[t:t + H], goals[t:t + H], origin)
    if action_repr == "chunk_relative":  # displacements from the chunk's start grow along it
        assert np.abs(chunk[:, [0, 1, 2]]).max() > POS_SCALE * np.abs(ep.actions[t, :3]).max()
    else:  # world-frame goals: where the hand was sent, near where it is
        np.testing.assert_allclose(chunk[:, 0:3], goals[t:t + H, 0], atol=1e-12)
        assert np.abs(chunk[0, 0:3] - hands[t, 0]).max() < 0.1
    for k in range(H):  # executed on the states it was recorded on: the recorded actions, exactly
        np.testing.assert_allclose(to_env_action(chunk[k], origin, hands[t + k]), ep.actions[t + k], atol=1e-9)
    # rotation and gripper parts are kept as stored
    np.testing.assert_array_equal(chunk[:, 3:7], ep.actions[t:t + H, 3:7])
    np.testing.assert_array_equal(chunk[:, 13], ep.actions[t:t + H, 13])


def test_conversion_clips_to_the_action_space_and_unknown_names_are_refused():
    row = np.zeros(14)
    row[0] = 1.0  # a goal 1 m ahead: more than one step can reach
    action = to_env_action(row, np.zeros((2, 3)), np.zeros((2, 3)))
    assert action[0] == 1.0 and np.all(np.abs(action) <= 1.0)
    with pytest.raises(ValueError, match="action_repr must be one of"):
        check_action_repr("absolute")
    with pytest.raises(ValueError, match="not a goal representation"):
        chunk_origin("delta", np.zeros((2, 3)))


@pytest.mark.parametrize("action_repr", ["chunk_relative", "chunk_absolute"])
def test_dataset_items_carry_goal_chunks(tiny_dataset, action_repr):
    path = tiny_dataset[0]
    cfg = WindowConfig(fields=(), obs="lowdim", cams=(), action_repr=action_repr)
    norms = fit_vla_normalizers([path], cfg)
    assert np.asarray(norms["action"].q01).shape == (30, 14)  # per chunk step
    ds = VLAWindowDataset([path], "train", cfg, norms, train=False)
    i = ds.demos[0].T // 2
    item = ds[i]
    d_idx, t = ds.locate(i)
    demo = ds.demos[d_idx]
    raw = norms["action"].denormalize(item["actions"].double().numpy())
    for k in range(5):
        np.testing.assert_allclose(to_env_action(raw[k], chunk_origin(action_repr, demo.hand_pos[t]), demo.hand_pos[t + k]),
                                   demo.actions[t + k], atol=1e-5)
    # past the episode's end: hold where the demo left the hand
    last = ds[len(ds) - 1]
    tail = norms["action"].denormalize(last["actions"].double().numpy())
    assert not last["action_pad_mask"][1:].any()
    np.testing.assert_allclose(tail[1:, :3], tail[1:2, :3].repeat(29, 0), atol=1e-5)


def _recorded_chunk(tiny_dataset, t_of_T):
    ep = store.read_episode(tiny_dataset[0], 0, load_images=False)
    hands = hand_positions(ep.obs["eef_pose"])
    goals = commanded_goals(ep.actions, hands)
    t = t_of_T(len(ep.actions))
    return ep.actions, hands, goals, t


def test_each_half_of_a_dual_chunk_round_trips_to_the_recorded_actions(tiny_dataset):
    actions, hands, goals, t = _recorded_chunk(tiny_dataset, lambda T: T // 2 - 30)
    H = 30
    dual = goal_chunk_target("chunk_dual", actions[t:t + H], goals[t:t + H], hands[t])
    assert dual.shape == (H, 20)
    np.testing.assert_allclose(dual[:, :14], to_goal_chunk(actions[t:t + H], goals[t:t + H], np.zeros((2, 3))))
    np.testing.assert_allclose(dual[:, 14:17], goals[t:t + H, 0] - hands[t, 0], atol=1e-12)
    np.testing.assert_allclose(dual[:, 17:20], goals[t:t + H, 1] - hands[t, 1], atol=1e-12)
    moving = chunk_motion(dual[:, :14])
    assert moving > 0.005  # mid-episode the goals travel more than the default hold threshold
    for hold_m, want_held in ((moving / 2, False), (moving * 2, True)):
        chunk, origin, held = select_dual(dual, hands[t], hold_m)
        assert held is want_held and chunk.shape == (H, 14)
        np.testing.assert_allclose(origin, hands[t] if held else np.zeros((2, 3)))
        for k in range(H):  # either half, executed on the recorded states: the recorded actions
            np.testing.assert_allclose(to_env_action(chunk[k], origin, hands[t + k]), actions[t + k], atol=1e-9)


def test_a_still_dual_chunk_holds_with_relative_goals_and_bad_chunks_are_refused():
    start = np.array([[0.1, -0.2, 1.0], [0.1, 0.2, 1.0]])
    dual = np.zeros((16, 20))
    dual[:, 0:3], dual[:, 7:10] = start[0] + 0.003, start[1] + 0.003  # absolute goals 5 mm off the hand
    dual[:, 14:17] = dual[:, 17:20] = 0.0005  # relative goals: half a millimetre, constant
    chunk, origin, held = select_dual(dual, start, 0.005)
    assert held
    row = to_env_action(chunk[0], origin, start)
    np.testing.assert_allclose(row[0:3], 0.0005 / POS_SCALE)  # a hold, not the absolute half's 3 mm pull
    with pytest.raises(ValueError, match=r"\(H, 20\)"):
        select_dual(np.zeros((16, 14)), start, 0.005)
    with pytest.raises(ValueError, match="both origins"):
        chunk_origin("chunk_dual", start)


def test_dual_dataset_items_and_bad_hold_thresholds(tiny_dataset):
    path = tiny_dataset[0]
    cfg = WindowConfig(fields=(), obs="lowdim", cams=(), action_horizon=16, action_repr="chunk_dual")
    norms = fit_vla_normalizers([path], cfg)
    assert np.asarray(norms["action"].q01).shape == (16, 20)
    ds = VLAWindowDataset([path], "train", cfg, norms, train=False)
    i = ds.demos[0].T // 2
    d_idx, t = ds.locate(i)
    demo = ds.demos[d_idx]
    raw = norms["action"].denormalize(ds[i]["actions"].double().numpy())
    assert raw.shape == (16, 20)
    for hold_m in (0.0, 1.0):  # forced to each half
        chunk, origin, _ = select_dual(raw, demo.hand_pos[t], hold_m)
        for k in range(5):
            np.testing.assert_allclose(to_env_action(chunk[k], origin, demo.hand_pos[t + k]), demo.actions[t + k],
                                       atol=1e-5)
    wrong = WindowConfig(fields=(), obs="lowdim", cams=(), action_horizon=16, action_repr="chunk_absolute")
    with pytest.raises(ValueError, match=r"\(16, 20\)"):
        VLAWindowDataset([path], "train", cfg, fit_vla_normalizers([path], wrong), train=False)
    with pytest.raises(ValueError, match="dual_hold_mm"):
        WindowConfig(fields=(), obs="lowdim", cams=(), action_repr="chunk_dual", dual_hold_mm=float("nan"))


def test_chunk_motion_is_the_goals_spread_not_their_offset_from_the_hand():
    still = np.zeros((16, 14))
    still[:, 0:3] = (0.004, -0.003, 0.002)  # a constant offset: OSC holds the hand a few mm off its goal
    still[:, 7:10] = (0.01, 0.0, 0.0)
    assert chunk_motion(still) == 0.0
    moving = still.copy()
    moving[:, 9] += np.linspace(0.0, 0.02, 16)  # the left hand's goal rises 2 cm over the chunk
    assert np.isclose(chunk_motion(moving), 0.02)
    moving[:, 6] = 1.0  # the gripper command is not a position
    assert np.isclose(chunk_motion(moving), 0.02)
