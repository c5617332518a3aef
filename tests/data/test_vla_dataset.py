"""Stage-2 windows on a real generated dataset: shapes per field, alignment of every window, errors."""

from __future__ import annotations

import json
import re
import shutil

import h5py
import numpy as np
import pytest
import torch

from fmvla.data import store
from fmvla.data.history_dataset import fit_normalizer, load_histories
from fmvla.data.vla_dataset import (
    FIELDS,
    ROT6D_MIN_RANGE,
    EventSampling,
    VLAWindowDataset,
    WindowConfig,
    denormalize_actions,
    fit_vla_normalizers,
    frames_at,
    hand_relative_positions,
    lowdim_observation,
    normalizers_from_state_dict,
    normalizers_state_dict,
    process_stream,
    rot6d_channels,
    rotation_6d,
    stride_offsets,
    tap_offsets,
    vla_collate,
)
from fmvla.data.wrench_pipeline import ema, resample_causal

BASE_KEYS = {"actions", "action_pad_mask", "state", "instruction", "task", "demo", "path", "target", "t",
             "events_so_far", "object_state"}


@pytest.fixture(scope="module")
def norms(tiny_dataset):
    return fit_vla_normalizers([tiny_dataset[0]], WindowConfig(obs="lowdim"))


@pytest.fixture(scope="module")
def episode(tiny_dataset):
    """The first training demo, raw, as the store reads it (item index t of a train dataset = its step t)."""
    path = tiny_dataset[0]
    with h5py.File(path, "r") as f:
        name = f["mask/train"][0].decode()
    return store.read_episode(path, name, load_images=False)


def make(path, norms, fields, train=False, **kw):
    cfg = WindowConfig(fields=fields, obs=kw.pop("obs", "lowdim"), **kw)
    return VLAWindowDataset([path], "train", cfg, norms, train=train, seed=0)


def copy_of(path, tmp_path, name="copy.hdf5"):
    out = tmp_path / name
    shutil.copyfile(path, out)
    return out


def test_offsets_match_the_paper_at_our_rates():
    np.testing.assert_array_equal(tap_offsets(0.9, 10, 20.0), np.arange(-18, 1, 2))  # state window at 20 Hz
    np.testing.assert_array_equal(tap_offsets(0.9, 10, 30.0), np.arange(-27, 1, 3))  # TA-VLA at 30 Hz
    np.testing.assert_array_equal(tap_offsets(0.9, 1, 20.0), [0])
    np.testing.assert_array_equal(stride_offsets(5, 1.5, 20.0), [-120, -90, -60, -30, 0])
    np.testing.assert_array_equal(stride_offsets(1, 1.5, 20.0), [0])
    assert frames_at(0, 100.0, 30.0) == 1 and frames_at(10, 100.0, 30.0) == 4
    np.testing.assert_array_equal(frames_at(np.array([0, 5, 10]), 20.0, 30.0), [1, 8, 16])


@pytest.mark.parametrize("field", FIELDS)
def test_item_shapes_per_field(tiny_dataset, norms, episode, field):
    ds = make(tiny_dataset[0], norms, {field}, visual_history_frames=3)
    T, t = episode.num_steps, 40
    item = ds[t]
    extra = {
        "force_history": {"force_history": (frames_at(episode.obs_wrench_index[t], 100.0, 30.0), 6)},
        "state_history": {"state_history": (frames_at(t, 20.0, 30.0), 16)},
        "state_window": {"state_window": (10, 16)},
        "ta_vla": {"wrench_window": (10, 6), "future_wrench": (30, 6)},
        "visual_history": {},
    }[field]
    assert set(item) == BASE_KEYS | set(extra)
    D = episode.obs["object_state"].shape[1] + episode.obs["eef_pose"].shape[1]  # lowdim_observation
    assert item["object_state"].shape == ((3, D) if field == "visual_history" else (D,))
    assert item["actions"].shape == (30, 14) and item["state"].shape == (16,) and item["action_pad_mask"].all()
    assert item["instruction"] == episode.instruction and int(item["target"]) == episode.target
    assert int(item["t"]) == t and len(ds) >= T
    for key, shape in extra.items():
        assert tuple(item[key].shape) == shape and item[key].dtype == torch.float32, key
    expect_events = {k: int(v[t]) for k, v in episode.events.items()}
    assert {k: int(v) for k, v in item["events_so_far"].items()} == expect_events


def test_hand_relative_positions_are_each_objects_offset_from_each_hand():
    # two objects at known places, right hand at (1, 2, 3), left hand at (-1, 0, 0.5); quats are not positions
    objects = np.array([0.1, 0.2, 0.3, 1, 0, 0, 0, 2.0, 2.0, 2.0, 0, 1, 0, 0])
    eef = np.array([1, 2, 3, 1, 0, 0, 0, -1, 0, 0.5, 0, 0, 1, 0], dtype=float)
    rel = hand_relative_positions(objects, eef)
    np.testing.assert_allclose(rel, [-0.9, -1.8, -2.7, 1.1, 0.2, -0.2, 1.0, 0.0, -1.0, 3.0, 2.0, 1.5])
    stacked = hand_relative_positions(np.stack([objects, objects]), np.stack([eef, eef]))  # a time axis
    np.testing.assert_allclose(stacked, [rel, rel])
    obs = {"object_state": objects, "eef_pose": eef}
    np.testing.assert_array_equal(lowdim_observation(obs, hand_relative=True), np.concatenate([objects, eef, rel]))
    np.testing.assert_array_equal(lowdim_observation(obs), np.concatenate([objects, eef]))
    with pytest.raises(ValueError, match="multiple of 7"):
        hand_relative_positions(objects[:10], eef)
    with pytest.raises(ValueError, match="eef_pose has 7 values"):
        hand_relative_positions(objects, eef[:7])


def test_hand_relative_lowdim_items_carry_the_offsets_and_rgb_refuses_the_option(tiny_dataset, episode):
    cfg = WindowConfig(obs="lowdim", lowdim_hand_relative=True)
    norms = fit_vla_normalizers([tiny_dataset[0]], cfg)
    ds = VLAWindowDataset([tiny_dataset[0]], "train", cfg, norms, train=False, seed=0)
    t = 40
    raw = lowdim_observation({k: episode.obs[k][t] for k in ("object_state", "eef_pose")}, hand_relative=True)
    np.testing.assert_allclose(ds[t]["object_state"].numpy(), norms["object_state"].normalize(raw), atol=1e-6)
    assert raw.shape == (episode.obs["object_state"].shape[1] + 14 + 6 * (episode.obs["object_state"].shape[1] // 7),)
    with pytest.raises(ValueError, match="lowdim_hand_relative is an obs=lowdim feature"):
        WindowConfig(obs="rgb", lowdim_hand_relative=True)


def test_near_field_offsets_are_fine_near_the_object_and_saturate_far_from_it(tiny_dataset, episode):
    objects = np.array([0.1, 0.2, 0.3, 1, 0, 0, 0])
    eef = np.array([0.11, 0.17, 0.3, 1, 0, 0, 0, -1, 0, 0.5, 0, 0, 1, 0], dtype=float)  # right hand 1 / 3 cm off
    obs = {"object_state": objects, "eef_pose": eef}
    rel = hand_relative_positions(objects, eef)
    x = lowdim_observation(obs, hand_relative=True, near_mm=30.0)
    np.testing.assert_array_equal(x[:-6], lowdim_observation(obs, hand_relative=True))
    np.testing.assert_allclose(x[-6:], np.tanh(rel / 0.03))
    np.testing.assert_allclose(x[-6:-3], [np.tanh(-1 / 3), np.tanh(1.0), 0.0])  # 1 cm and 3 cm: order one
    assert (np.abs(x[-3:-1]) > 0.999).all()  # the left hand, a metre away: saturated
    with pytest.raises(ValueError, match="needs hand_relative"):
        lowdim_observation(obs, near_mm=30.0)
    # a dataset item and the policy's runtime both build it from the window config
    cfg = WindowConfig(obs="lowdim", lowdim_hand_relative=True, lowdim_near_mm=30)
    norms = fit_vla_normalizers([tiny_dataset[0]], cfg)
    ds = VLAWindowDataset([tiny_dataset[0]], "train", cfg, norms, train=False, seed=0)
    raw = lowdim_observation({k: episode.obs[k][40] for k in ("object_state", "eef_pose")}, True, near_mm=30.0)
    np.testing.assert_allclose(ds[40]["object_state"].numpy(), norms["object_state"].normalize(raw), atol=1e-6)
    n = episode.obs["object_state"].shape[1] // 7
    assert raw.shape == (7 * n + 14 + 12 * n,)
    rot6d = WindowConfig(obs="lowdim", lowdim_hand_relative=True, lowdim_near_mm=30, lowdim_rotation="rot6d")
    np.testing.assert_array_equal(rot6d_channels(9 * n + 18 + 12 * n, rot6d),
                                  rot6d_channels(9 * n + 18, WindowConfig(obs="lowdim", lowdim_rotation="rot6d")))
    for bad, message in ((0, "expected null or a distance > 0 mm"), ("far", "expected null or a distance"),
                         (float("nan"), "expected null or a distance")):
        with pytest.raises(ValueError, match=message):
            WindowConfig(obs="lowdim", lowdim_hand_relative=True, lowdim_near_mm=bad)
    with pytest.raises(ValueError, match="needs lowdim_hand_relative=true"):
        WindowConfig(obs="lowdim", lowdim_near_mm=30)


def test_rotation_6d_is_two_rotation_matrix_columns_whatever_the_quaternion_sign():
    import mujoco
    from robosuite.utils import transform_utils as T

    rng = np.random.default_rng(0)
    for _ in range(20):
        xyzw = rng.normal(size=4)
        xyzw /= np.linalg.norm(xyzw)
        wxyz = xyzw[[3, 0, 1, 2]]
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, wxyz)
        expect = mat.reshape(3, 3)[:, :2].T.reshape(6)  # column 0, then column 1
        np.testing.assert_allclose(rotation_6d(wxyz, "wxyz"), expect, atol=1e-12)
        np.testing.assert_allclose(rotation_6d(xyzw, "xyzw"), T.quat2mat(xyzw)[:, :2].T.reshape(6), atol=1e-6)
        np.testing.assert_allclose(rotation_6d(-wxyz, "wxyz"), expect, atol=1e-12)  # q and -q: one rotation
        np.testing.assert_allclose(rotation_6d(3.0 * wxyz, "wxyz"), expect, atol=1e-12)  # scale-free
    # a hidden object (cups' covered block) is all zeros and stays zeros; a time axis is kept
    np.testing.assert_array_equal(rotation_6d(np.zeros((2, 4)), "wxyz"), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="order must be"):
        rotation_6d(np.ones(4), "zyx")


def test_rot6d_lowdim_observation_replaces_each_quaternion_and_has_no_sign_jumps(tiny_dataset, episode):
    objects = np.array([0.1, 0.2, 0.3, 1, 0, 0, 0, 2.0, 2.0, 2.0, 0, 0, 0, 0])  # the second one hidden (zeros)
    down = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 1e-4])  # xyzw, a gripper pointing down: w near 0
    eef = np.concatenate([[1, 2, 3], down, [-1, 0, 0.5], -down])
    obs = {"object_state": objects, "eef_pose": eef}
    x = lowdim_observation(obs, rotation="rot6d")
    assert x.shape == (2 * 9 + 2 * 9,)
    np.testing.assert_array_equal(x[:3], objects[:3])
    np.testing.assert_allclose(x[3:9], [1, 0, 0, 0, 1, 0], atol=1e-12)  # the identity
    np.testing.assert_array_equal(x[9:18], [2, 2, 2, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(x[21:27], x[30:36], atol=1e-12)  # both hands hold one rotation of opposite signs
    with_rel = lowdim_observation(obs, hand_relative=True, rotation="rot6d")
    np.testing.assert_array_equal(with_rel, np.concatenate([x, hand_relative_positions(objects, eef)]))
    with pytest.raises(ValueError, match="rotation must be one of"):
        lowdim_observation(obs, rotation="euler")
    # a hand turning slowly through 180 degrees about x, as the env reports it (robosuite's mat2quat, w >= 0):
    # its quaternion jumps to the other sign at w = 0, the 6D rotation moves smoothly
    from robosuite.utils import transform_utils as T

    angles = np.linspace(np.pi - 0.05, np.pi + 0.05, 41)
    quats = np.stack([T.mat2quat(T.euler2mat(np.array([a, 0.0, 0.0]))) for a in angles])
    steps = {rot: np.abs(np.diff(lowdim_observation({"object_state": np.tile(objects, (41, 1)),
                                                     "eef_pose": np.concatenate([np.tile(eef[:3], (41, 1)), quats,
                                                                                 np.tile(eef[7:], (41, 1))], 1)},
                                                    rotation=rot), axis=0)).max() for rot in ("quat", "rot6d")}
    assert steps["quat"] > 1.5 and steps["rot6d"] < 0.01, steps
    raw = {k: episode.obs[k] for k in ("object_state", "eef_pose")}
    cfg = WindowConfig(obs="lowdim", lowdim_rotation="rot6d")
    norms = fit_vla_normalizers([tiny_dataset[0]], cfg)
    ds = VLAWindowDataset([tiny_dataset[0]], "train", cfg, norms, train=False, seed=0)
    t = 40
    np.testing.assert_allclose(ds[t]["object_state"].numpy(),
                               norms["object_state"].normalize(lowdim_observation(
                                   {k: v[t] for k, v in raw.items()}, rotation="rot6d")), atol=1e-6)
    # the rotation entries keep their own [-1, 1] scale (an upright object's are near constant: fitted
    # quantiles would blow a small tilt up); positions are fitted as before
    channels = rot6d_channels(raw["object_state"].shape[1] // 7 * 9 + 18, cfg)
    assert len(channels) == 6 * (raw["object_state"].shape[1] // 7 + 2)
    np.testing.assert_array_equal(norms["object_state"].q01[channels], -1.0)
    np.testing.assert_array_equal(norms["object_state"].q99[channels], 1.0)
    quat_norms = fit_vla_normalizers([tiny_dataset[0]], WindowConfig(obs="lowdim"))["object_state"]
    np.testing.assert_array_equal(norms["object_state"].q01[:3], quat_norms.q01[:3])  # the first object's position
    # rot6d_scale=fitted: the 1-99% ranges of the rotation entries, at least ROT6D_MIN_RANGE wide about their centre
    fitted = fit_vla_normalizers([tiny_dataset[0]], WindowConfig(obs="lowdim", lowdim_rotation="rot6d",
                                                                 rot6d_scale="fitted"))["object_state"]
    train = VLAWindowDataset([tiny_dataset[0]], "train", cfg, norms, train=False)  # the unit range: raw entries
    rot = np.concatenate([d.object_state for d in train.demos])[:, channels]
    lo, hi = np.quantile(rot, 0.01, axis=0), np.quantile(rot, 0.99, axis=0)
    width = fitted.q99[channels] - fitted.q01[channels]
    np.testing.assert_allclose(width, np.maximum(hi - lo, ROT6D_MIN_RANGE), atol=1e-9)
    np.testing.assert_allclose((fitted.q01 + fitted.q99)[channels] / 2, (lo + hi) / 2, atol=1e-9)
    assert (width < 2.0).all() and (np.isclose(width, ROT6D_MIN_RANGE)).any()  # the floor is hit by a still object
    np.testing.assert_array_equal(np.delete(fitted.q01, channels), np.delete(norms["object_state"].q01, channels))
    with pytest.raises(ValueError, match="rot6d_scale='fitted' scales 6D rotations"):
        WindowConfig(obs="lowdim", rot6d_scale="fitted")
    with pytest.raises(ValueError, match="rot6d_scale must be one of"):
        WindowConfig(obs="lowdim", lowdim_rotation="rot6d", rot6d_scale="wide")
    rel_cfg = WindowConfig(obs="lowdim", lowdim_rotation="rot6d", lowdim_hand_relative=True)
    np.testing.assert_array_equal(rot6d_channels(len(channels) // 6 * 15 - 12, rel_cfg), channels)
    with pytest.raises(ValueError, match="does not split into objects and two hands"):
        rot6d_channels(20, cfg)
    with pytest.raises(ValueError, match="lowdim_rotation='rot6d' is an obs=lowdim feature"):
        WindowConfig(obs="rgb", lowdim_rotation="rot6d")
    with pytest.raises(ValueError, match="lowdim_rotation must be one of"):
        WindowConfig(obs="lowdim", lowdim_rotation="matrix")


def test_state_window_taps_clamp_at_the_episode_start(tiny_dataset, norms, episode):
    ds = make(tiny_dataset[0], norms, {"state_window"})
    js = norms["state"].normalize(episode.obs["joint_state"])
    first = ds[0]["state_window"].numpy()
    np.testing.assert_allclose(first, np.repeat(js[:1], 10, axis=0), atol=1e-6)  # t=0: the first state x10
    idx = np.clip(7 + np.arange(-18, 1, 2), 0, None)  # partly before the start
    np.testing.assert_allclose(ds[7]["state_window"].numpy(), js[idx], atol=1e-6)
    np.testing.assert_allclose(ds[7]["state"].numpy(), js[7], atol=1e-6)
    assert idx[0] == 0 and idx[-1] == 7


def test_force_history_grows_and_equals_processing_the_raw_prefix(tiny_dataset, norms, episode):
    ds = make(tiny_dataset[0], norms, {"force_history", "state_history"})
    raw, oi, T = episode.wrench["right"].astype(np.float64), episode.obs_wrench_index, episode.num_steps
    full = process_stream(raw, 100.0)
    lengths = []
    for t in (0, 1, 2, 7, T // 2, T - 1):
        prefix = ema(resample_causal(raw[: oi[t] + 1], 100.0, 30.0), 0.3)  # what existed at obs t
        assert len(prefix) == frames_at(oi[t], 100.0, 30.0)
        np.testing.assert_allclose(full[: len(prefix)], prefix, rtol=0, atol=1e-9)  # causal: slice == prefix
        item = ds[t]
        np.testing.assert_allclose(item["force_history"].numpy(), norms["wrench"].normalize(prefix),
                                   rtol=1e-6, atol=1e-6)
        js_prefix = process_stream(episode.obs["joint_state"][: t + 1].astype(np.float64), 20.0)
        np.testing.assert_allclose(item["state_history"].numpy(), norms["joint_history"].normalize(js_prefix),
                                   rtol=1e-6, atol=1e-6)
        lengths.append(len(item["force_history"]))
    assert lengths[0] == 1 and all(b > a for a, b in zip(lengths, lengths[1:]))
    assert lengths[-1] < len(full)  # the samples after the last action are still future at obs T-1


def test_noise_prepad_only_in_training(tiny_dataset, norms):
    path = tiny_dataset[0]
    ev = make(path, norms, {"force_history", "state_history"}, prepad_max_frames=50)
    tr = make(path, norms, {"force_history", "state_history"}, train=True, prepad_max_frames=50)
    for key in ("force_history", "state_history"):
        clean = ev[60][key]
        assert torch.equal(ev[60][key], clean)  # evaluation is deterministic, never padded
        padded = [tr[60][key] for _ in range(12)]
        lengths = {len(x) for x in padded}
        assert min(lengths) >= len(clean) and max(lengths) > len(clean) and len(lengths) > 1
        for x in padded:  # the noise is a prefix: the real history sits unchanged at the end
            assert torch.equal(x[len(x) - len(clean):], clean)
        noise = torch.cat([x[: len(x) - len(clean)] for x in padded])
        assert 0.02 < noise.std() < 0.08  # sigma 0.05


def test_ta_vla_window_and_future_wrench_chunk_alignment(tiny_dataset, norms, episode):
    ds = make(tiny_dataset[0], norms, {"ta_vla"})
    T = episode.num_steps
    assert np.array_equal(episode.obs_wrench_index, 5 * np.arange(T))  # 100 Hz samples, 20 Hz obs
    frames = norms["wrench"].normalize(process_stream(episode.wrench["right"].astype(np.float64), 100.0))
    M = len(frames)
    for t in (3, 100, T - 5, T - 1):
        item = ds[t]
        # frame at obs time s / 20 s is floor(s / 20 * 30); the future one is after action t+h acted
        window = np.clip(int(np.floor(1.5 * t)) + np.arange(-27, 1, 3), 0, None)
        np.testing.assert_allclose(item["wrench_window"].numpy(), frames[window], atol=1e-6)
        future = np.minimum(np.floor(1.5 * (t + 1 + np.arange(30))).astype(int), M - 1)
        np.testing.assert_allclose(item["future_wrench"].numpy(), frames[future], atol=1e-6)
    # the first future frame is the next obs's current frame
    assert torch.equal(ds[100]["future_wrench"][0], ds[101]["wrench_window"][-1])
    assert torch.equal(ds[T - 1]["future_wrench"][0], torch.from_numpy(frames[M - 1].astype(np.float32)))


def test_action_chunk_pads_with_hold_at_the_episode_end(tiny_dataset, norms, episode):
    ds = make(tiny_dataset[0], norms, {"state_window"})
    T, raw = episode.num_steps, episode.actions.astype(np.float64)
    item = ds[T - 10]
    np.testing.assert_array_equal(item["action_pad_mask"].numpy(), np.arange(30) < 10)
    np.testing.assert_allclose(item["actions"][:10].numpy(), norms["action"].normalize(raw[T - 10:]), atol=1e-6)
    back = denormalize_actions(item["actions"], norms)
    assert isinstance(back, torch.Tensor) and back.dtype == torch.float32
    hold = np.zeros(14)
    hold[[6, 13]] = raw[-1, [6, 13]]
    np.testing.assert_allclose(back[10:].numpy(), np.repeat(hold[None], 20, axis=0), atol=1e-5)
    np.testing.assert_allclose(back[:10].numpy(), raw[T - 10:], atol=1e-5)
    np.testing.assert_allclose(denormalize_actions(item["actions"].numpy(), norms)[:10], raw[T - 10:], atol=1e-5)
    assert ds[T - 30]["action_pad_mask"].all() and not ds[T - 29]["action_pad_mask"][-1]


def test_normalisers_round_trip_and_match_stage1(tiny_dataset, norms):
    path = tiny_dataset[0]
    assert set(norms) == {"state", "action", "wrench", "joint_history", "object_state"}
    restored = normalizers_from_state_dict(json.loads(json.dumps(normalizers_state_dict(norms))))
    for k, n in norms.items():
        np.testing.assert_array_equal(restored[k].q01, n.q01)
        np.testing.assert_array_equal(restored[k].q99, n.q99)
    stage1 = fit_normalizer(load_histories([path]))  # the frozen VAE was trained on these stats
    np.testing.assert_array_equal(norms["wrench"].q01, stage1.q01)
    np.testing.assert_array_equal(norms["wrench"].q99, stage1.q99)
    stage1_js = fit_normalizer(load_histories([path], stream="joint_state"))
    np.testing.assert_array_equal(norms["joint_history"].q99, stage1_js.q99)
    a = make(path, restored, {"ta_vla", "state_window"})[50]
    b = VLAWindowDataset([path], "train", WindowConfig(fields={"ta_vla", "state_window"}, obs="lowdim"),
                         None, train=False)[50]  # fitted on its own training split
    for key in ("actions", "state", "wrench_window", "future_wrench", "state_window"):
        assert torch.equal(a[key], b[key]), key
    valid = VLAWindowDataset([path], "valid", WindowConfig(fields={"state_window"}, obs="lowdim"))
    assert not valid.train  # evaluation by default on the valid split, with the TRAINING stats
    np.testing.assert_array_equal(valid.normalizers["action"].q99, norms["action"].q99)


def test_collate_pads_histories_and_sampler_balances_tasks(tiny_dataset, norms, tmp_path):
    path = tiny_dataset[0]
    other = copy_of(path, tmp_path, "other.hdf5")
    with h5py.File(other, "r+") as f:
        f["data"].attrs["task"] = "other"
    ds = VLAWindowDataset([path, other], "train", WindowConfig(fields={"force_history"}, obs="lowdim"), norms,
                          train=True)
    items = [ds[i] for i in (0, 50, len(ds) - 1)]
    batch = vla_collate(items)
    lengths = [len(x["force_history"]) for x in items]
    assert batch["force_history"].shape == (3, max(lengths), 6)
    assert batch["force_history_mask"].sum(1).tolist() == lengths
    assert (batch["force_history"][~batch["force_history_mask"]] == 0).all()
    assert batch["actions"].shape == (3, 30, 14) and batch["task"] == ["buttons", "buttons", "other"]
    assert batch["events_so_far"]["click"].shape == (3,)
    w = ds.sampling_weights()
    tasks = np.array([d.task for d in ds.demos for _ in range(d.T)])
    assert len(w) == len(ds) and w[tasks == "buttons"].sum() == pytest.approx(w[tasks == "other"].sum())


def test_near_event_sampling_weighs_the_window_around_each_event(tiny_dataset, norms, tmp_path):
    cfg = WindowConfig(fields={"state_window"}, obs="lowdim")
    ds = VLAWindowDataset([tiny_dataset[0]], "train", cfg, norms, train=True)
    near = EventSampling(weight=4.0, before_s=0.5, after_s=1.0)
    uniform, weighted = ds.sampling_weights(), ds.sampling_weights(near)
    assert torch.equal(ds.sampling_weights(EventSampling()), uniform)
    start = 0
    for d in ds.demos:
        clicks = np.flatnonzero(np.diff(d.events["click"]) > 0) + 1
        assert len(clicks) == d.target  # the expert pressed as asked: there are events to sample near
        rate = d.control_rate
        t = np.arange(d.T)
        expected = np.zeros(d.T, bool)
        for step in clicks:  # 0.5 s before to 1 s after, at the demo's control rate
            expected |= (t >= step - round(0.5 * rate)) & (t <= step + round(1.0 * rate))
        ratio = (weighted[start:start + d.T] / uniform[start:start + d.T]).numpy()
        np.testing.assert_allclose(ratio, np.where(expected, 4.0, 1.0))
        start += d.T
    drawn = torch.tensor(list(ds.sampler(4000, seed=1, near_event=near)))
    mask = torch.from_numpy(np.concatenate([near.mask(d) for d in ds.demos]))
    share = mask[drawn].double().mean().item()
    base = mask.double().mean().item()
    assert share == pytest.approx(4 * base / (4 * base + 1 - base), abs=0.03)  # what the weights imply

    quiet = copy_of(tiny_dataset[0], tmp_path, "no_events.hdf5")
    with h5py.File(quiet, "r+") as f:
        for name in store.demo_names(f["data"]):
            del f["data"][name]["events"]
    ds = VLAWindowDataset([quiet], "train", cfg, norms, train=True)
    with pytest.raises(ValueError, match=r"near_event_weight=4.0.*no_events.hdf5"):
        ds.sampling_weights(near)
    with pytest.raises(ValueError, match="near_event_weight must be >= 1"):
        EventSampling(weight=0.5)
    with pytest.raises(ValueError, match="near_event_window_s"):
        EventSampling(weight=2.0, before_s=-1.0)


def _pattern(t: int, v: int, h: int = 4, w: int = 6) -> np.ndarray:
    # distinct per step, camera, row, column and channel, so any mix-up of axes shows
    y, x, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    return ((t + 40 * v + 7 * y + 3 * x + c) % 256).astype(np.uint8)


def test_rgb_images_and_visual_history(tiny_dataset, norms, tmp_path):
    out = copy_of(tiny_dataset[0], tmp_path, "rgb.hdf5")
    cams = ("head", "right_wrist", "left_wrist")
    with h5py.File(out, "r+") as f:
        for name in store.demo_names(f["data"]):
            T = f["data"][name]["actions"].shape[0]
            for v, cam in enumerate(cams):
                f["data"][name]["obs"].create_dataset(f"{cam}_rgb", data=np.stack([_pattern(t, v) for t in range(T)]))

    def expect(steps):
        return np.stack([[_pattern(s, v).transpose(2, 0, 1) for v in range(3)] for s in steps]) / 127.5 - 1.0

    hist = make(out, norms, {"visual_history"}, obs="rgb", visual_history_frames=3)
    item = hist[40]
    assert item["images"].shape == (3, 3, 3, 4, 6) and "object_state" not in item
    np.testing.assert_allclose(item["images"].numpy(), expect([0, 10, 40]), atol=1e-6)  # -60 clamps to 0
    assert item["images"].min() >= -1 and item["images"].max() <= 1
    current = make(out, norms, {"state_window"}, obs="rgb")[40]["images"]
    np.testing.assert_allclose(current.numpy(), expect([40])[0], atol=1e-6)
    one = make(out, norms, {"visual_history"}, obs="rgb", visual_history_frames=1)[40]["images"]
    assert torch.equal(one[0], current)  # K=1 is exactly the current frame
    assert vla_collate([hist[0], hist[40]])["images"].shape == (2, 3, 3, 3, 4, 6)


def test_bad_input_names_file_demo_key_and_index(tiny_dataset, norms, tmp_path):
    path = tiny_dataset[0]
    with h5py.File(path, "r") as f:
        demo = f["mask/train"][0].decode()
    with pytest.raises(store.DatasetError, match=rf"{re.escape(str(path))}: {demo} has no 'obs/head_rgb'.*fmvla rerender"):
        make(path, norms, {"state_window"}, obs="rgb")

    def broken(name, edit):
        out = copy_of(path, tmp_path, name)
        with h5py.File(out, "r+") as f:
            edit(f["data"][demo])
        return out

    bad = broken("nan_js.hdf5", lambda g: g["obs/joint_state"].__setitem__((7, 3), np.nan))
    with pytest.raises(store.DatasetError, match=re.escape(f"nan_js.hdf5: {demo} 'obs/joint_state' has NaN/inf at sample 7")):
        make(bad, norms, {"state_window"})
    bad = broken("inf_wrench.hdf5", lambda g: g["wrench/right"].__setitem__((100, 2), np.inf))
    with pytest.raises(store.DatasetError, match=re.escape(f"{demo} 'wrench/right' has NaN/inf at sample 100")):
        make(bad, norms, {"force_history"})
    bad = broken("no_wrench.hdf5", lambda g: g["wrench"].__delitem__("right"))
    with pytest.raises(store.DatasetError, match=re.escape(f"no_wrench.hdf5: {demo} is missing 'wrench/right'")):
        make(bad, norms, {"force_history"})


def test_config_and_normaliser_mismatches_are_refused(tiny_dataset, norms):
    with pytest.raises(ValueError, match="unknown \\['force'\\]"):
        WindowConfig(fields={"force"})
    with pytest.raises(ValueError, match="obs must be one of"):
        WindowConfig(obs="depth")
    with pytest.raises(ValueError, match="normalizers lack \\['joint_history'\\]"):
        make(tiny_dataset[0], {k: v for k, v in norms.items() if k != "joint_history"}, {"state_history"})
    with pytest.raises(ValueError, match="normalizer 'wrench' has \\(6,\\) channels"):
        make(tiny_dataset[0], norms, {"force_history"}, arms=("right", "left"))


def test_stage2_data_of_another_task_is_refused_at_start(tiny_dataset):
    """task=wipe with buttons data used to train, then evaluate every trial in a broken env (0%)."""
    from fmvla.lit.vla_datamodule import VLADataModule

    memory = {"name": "none", "encoder": "none"}
    with pytest.raises(ValueError, match=r"buttons.hdf5 holds task 'buttons' but the run's task=wipe"):
        VLADataModule(memory=memory, obs="lowdim", cameras=[], files=[str(tiny_dataset[0])], task="wipe")
    same = VLADataModule(memory=memory, obs="lowdim", cameras=[], files=[str(tiny_dataset[0])], task="buttons")
    assert same.paths == [tiny_dataset[0]]


def test_stage2_data_from_another_env_is_refused_at_start(tiny_dataset, buttons_env_kwargs):
    """Data of a changed env trained under the default task config used to be evaluated in the default env."""
    from hydra import compose, initialize_config_dir

    from fmvla.config import CONF_DIR
    from fmvla.lit.vla_datamodule import VLADataModule

    kwargs = dict(memory={"name": "none", "encoder": "none"}, obs="lowdim", cameras=[], files=[str(tiny_dataset[0])],
                  task="buttons")
    changed = {**buttons_env_kwargs, "force_limit": 50.0}
    with pytest.raises(ValueError, match=r"buttons.hdf5 was recorded in another env.*task.env.force_limit: data 70.0, "
                                         r"run 50.0.*\(task.env.force_limit=70.0\)"):
        VLADataModule(task_env=changed, **kwargs)
    # what is rendered and how long an episode may run are the evaluation's to choose; a key the run's config
    # lacks is the env's default, here the same value the data holds
    shown = {**buttons_env_kwargs, "horizon_s": 5.0, "cameras": [], "camera_height": 32, "render": True}
    shown.pop("force_limit_window_s")
    assert VLADataModule(task_env=shown, **kwargs).paths == [tiny_dataset[0]]
    with initialize_config_dir(str(CONF_DIR), version_base=None):  # train.py hands the run's task.env over
        cfg = compose("train", overrides=["+experiment=paper/pi05", "+preset=sim", "task=cups",
                                          "task.env.knob_length=0.06"])
    assert cfg.data.task_env.knob_length == 0.06 and cfg.data.task_env.cup_y_range == cfg.task.env.cup_y_range


def test_the_datamodule_samples_training_windows_near_events_as_configured(tiny_dataset):
    from fmvla.lit.vla_datamodule import VLADataModule

    memory = {"name": "none", "encoder": "none"}
    kwargs = dict(memory=memory, obs="lowdim", cameras=[], files=[str(tiny_dataset[0])], num_workers=0,
                  batch_size=4, steps_per_epoch=2)
    weights = {}
    for w in (1.0, 3.0):
        dm = VLADataModule(near_event_weight=w, near_event_window_s=[0.5, 1.0], **kwargs)
        dm.setup()
        weights[w] = dm.train_dataloader().sampler.weights
    near = torch.from_numpy(np.concatenate([EventSampling(3.0, 0.5, 1.0).mask(d) for d in dm.train_set.demos]))
    assert near.any() and not near.all()
    torch.testing.assert_close(weights[3.0] / weights[1.0], torch.where(near, 3.0, 1.0).double())
    with pytest.raises(ValueError, match=r"near_event_window_s must be \[seconds before, seconds after\]"):
        VLADataModule(near_event_weight=2.0, near_event_window_s=[1.0], **kwargs)


def test_instruction_swap_draws_another_target_only_where_the_chunk_ends_before_the_first_event(tiny_dataset, norms):
    from fmvla.data.vla_dataset import first_event_step

    plain = make(tiny_dataset[0], norms, (), train=True)
    ds = make(tiny_dataset[0], norms, (), train=True, instruction_swap=1.0, action_horizon=8)
    instructions = sorted({d.instruction for d in ds.demos})
    assert len(instructions) >= 2, "the tiny dataset should hold several targets"
    swapped, kept = set(), set()
    for d_idx, d in enumerate(ds.demos):
        first = first_event_step(d.events, d.T)
        assert 0 < first < d.T  # every buttons demo clicks, and not at its first step
        start = int(ds._ends[d_idx - 1]) if d_idx else 0
        early = [start + t for t in range(0, first - 8 + 1)]  # chunks of 8 steps that end before the first click
        late = [start + t for t in range(first - 7, d.T)]
        drawn = {ds[i]["instruction"] for i in early for _ in range(3)}
        assert drawn <= set(instructions)
        swapped |= drawn
        kept |= {ds[i]["instruction"] for i in late}
        assert kept <= {d.instruction for d in ds.demos}
        assert {ds[i]["instruction"] for i in late} == {d.instruction}
        assert all(plain[i]["instruction"] == d.instruction for i in early[:5])  # off by default
    assert swapped == set(instructions)  # before the first click every target's instruction is drawn
    valid = make(tiny_dataset[0], norms, (), train=False, instruction_swap=1.0)  # evaluation-side items: never
    assert all(valid[i]["instruction"] == valid.demos[valid.locate(i)[0]].instruction for i in range(0, len(valid), 7))
    assert first_event_step({"clicks": np.array([0, 0, 1, 1])}, 4) == 2 and first_event_step({}, 5) == 5
    with pytest.raises(ValueError, match="instruction_swap"):
        WindowConfig(instruction_swap=1.5)
