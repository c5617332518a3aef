"""experiments/feature_spread.py: one named row per position feature, layouts read from each demo's first step."""

from __future__ import annotations

import sys

import h5py
import numpy as np
import pytest

from fmvla.data.vla_dataset import WindowConfig, lowdim_observation
from fmvla.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import feature_spread  # noqa: E402


@pytest.mark.parametrize("rotation,hand_relative,near_mm", [("quat", False, None), ("rot6d", True, None),
                                                            ("rot6d", True, 30.0)])
def test_rows_name_every_position_and_read_the_first_frames(tiny_dataset, rotation, hand_relative, near_mm):
    path = tiny_dataset[0]
    cfg = WindowConfig(fields=(), obs="lowdim", lowdim_rotation=rotation, lowdim_hand_relative=hand_relative,
                       lowdim_near_mm=near_mm)
    rows = {name: rest for name, *rest in feature_spread.spread_table(str(path), cfg)}
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"])
        objects = np.stack([f["data"][d]["obs/object_state"][0] for d in demos]).astype(np.float64)
        hands = np.stack([f["data"][d]["obs/eef_pose"][0] for d in demos]).astype(np.float64)
    n = objects.shape[1] // 7
    per_pair = 3 * 2 * n * (hand_relative + (near_mm is not None))
    assert len(rows) == 3 * n + 6 + per_pair
    # the right hand's start and object 0's start, as the file holds them
    assert rows["right_hand.y"][2] == pytest.approx(hands[:, 1].std(), rel=1e-5)
    assert rows["object0.x"][2] == pytest.approx(objects[:, 0].std(), rel=1e-5)
    if hand_relative:
        assert rows["object0-right.x"][2] == pytest.approx((objects[:, 0] - hands[:, 0]).std(), rel=1e-5)
    for q01, q99, std, rel in rows.values():
        assert q01 <= q99 and std >= 0 and rel >= 0


@pytest.mark.parametrize("make", [lambda f: None, lambda f: f.create_group("data")])
def test_a_file_without_demos_is_named(tmp_path, make):
    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as f:
        make(f)
    with pytest.raises(ValueError, match="empty.hdf5"):
        feature_spread.spread_table(str(path), WindowConfig(fields=(), obs="lowdim"))


@pytest.mark.parametrize("rotation", ["quat", "rot6d"])
def test_names_follow_lowdim_observations_layout(rotation):
    """Three objects and two hands with distinct positions: each named value is the quantity its name says."""
    rng = np.random.default_rng(0)
    objects = np.concatenate([np.r_[rng.normal(size=3), 1.0, 0, 0, 0] for _ in range(3)])[None]  # [pos, wxyz] x 3
    hands = np.r_[rng.normal(size=3), 0, 0, 0, 1.0, rng.normal(size=3), 0, 0, 0, 1.0][None]  # [pos, xyzw] x 2
    cfg = WindowConfig(fields=(), obs="lowdim", lowdim_rotation=rotation, lowdim_hand_relative=True, lowdim_near_mm=30.0)
    values = lowdim_observation({"object_state": objects, "eef_pose": hands}, True, rotation, 30.0)[0]
    named = dict(zip(feature_spread.feature_names(3, cfg), values, strict=True))
    obj = {o: objects[0, 7 * o:7 * o + 3] for o in range(3)}
    hand = {"right": hands[0, 0:3], "left": hands[0, 7:10]}
    for o in range(3):
        for h in ("right", "left"):
            for a, axis in enumerate("xyz"):
                assert named[f"object{o}.{axis}"] == pytest.approx(obj[o][a])
                assert named[f"{h}_hand.{axis}"] == pytest.approx(hand[h][a])
                assert named[f"object{o}-{h}.{axis}"] == pytest.approx(obj[o][a] - hand[h][a])
                assert named[f"near(object{o}-{h}).{axis}"] == pytest.approx(np.tanh((obj[o][a] - hand[h][a]) / 0.03))
