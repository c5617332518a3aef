"""Action representations: a goal chunk (chunk_relative, chunk_absolute) turns back into the recorded env
actions on the recorded states, in the dataset and through the online policy's conversion."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.data import store
from fmvla.data.action_repr import (
    POS_SCALE,
    check_action_repr,
    chunk_origin,
    commanded_goals,
    hand_positions,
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
