"""Episode store: parts -> merged dataset round trip, validation failures, resumability, wrench plot."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from fmvla.data.store import (
    DatasetError,
    format_summary,
    merge_parts,
    read_episode,
    record_failure,
    scan_parts,
    validate_dataset,
    write_episodes,
    write_part,
)
from fmvla.tasks.episode import Episode
from fmvla.viz.wrench_plot import plot_demo_wrench

T = 40
SUB = 5  # wrench samples per control step
CONTROL_FREQ, WRENCH_FREQ = 20.0, 100.0
ROOT_ATTRS = {
    "task": "buttons",
    "control_freq": CONTROL_FREQ,
    "wrench_freq": WRENCH_FREQ,
    "env_kwargs": {"horizon": 400, "cameras": ["head", "right_wrist"]},
    "generator": {"expert": "scripted", "noise": 0.1},
    "note": "test",
}


def make_episode(seed: int, steps: int = T) -> Episode:
    rng = np.random.default_rng(seed)
    n = 1 + SUB * (steps - 1)
    press_steps = np.sort(rng.choice(np.arange(5, steps), size=1 + seed % 3, replace=False))
    clicks = np.zeros(steps, dtype=np.int32)
    for s in press_steps:
        clicks[s:] += 1
    wrench = {arm: rng.normal(0, 1, (n, 6)).astype(np.float32) for arm in ("right", "left")}
    return Episode(
        task="buttons",
        seed=seed,
        target=len(press_steps),
        instruction=f"press the button {len(press_steps)} times",
        env_kwargs={"horizon": 400, "cameras": ["head", "right_wrist"]},
        layout={"button_xy": [0.1 * seed, -0.2], "table_height": 0.8},
        actions=rng.uniform(-1, 1, (steps, 7)).astype(np.float32),
        states=rng.normal(size=(steps, 30)),
        obs={
            "joint_state": rng.normal(size=(steps, 16)).astype(np.float32),
            "eef_pose": rng.normal(size=(steps, 14)).astype(np.float32),
            "object_state": rng.normal(size=(steps, 3)),
            "time": np.arange(steps) / CONTROL_FREQ,
            "head_rgb": rng.integers(0, 255, (steps, 8, 8, 3), dtype=np.uint8),
            "right_wrist_rgb": rng.integers(0, 255, (steps, 8, 8, 3), dtype=np.uint8),
        },
        wrench=wrench,
        wrench_clean={arm: (w * 0.5).astype(np.float32) for arm, w in wrench.items()},
        wrench_time=np.arange(n) / WRENCH_FREQ,
        obs_wrench_index=np.arange(steps, dtype=np.int64) * SUB,
        events={"click": clicks},
        event_times={"click": press_steps / CONTROL_FREQ - 0.01},
        success=True,
        failure_reason=None,
        info={"expert": {"speed": 0.05 + seed}},
    )


def assert_episode_equal(a: Episode, b: Episode) -> None:
    for name in (
        "task",
        "seed",
        "target",
        "instruction",
        "env_kwargs",
        "layout",
        "success",
        "failure_reason",
        "info",
    ):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("actions", "states", "wrench_time", "obs_wrench_index"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    for name in ("obs", "wrench", "wrench_clean", "events", "event_times"):
        x, y = getattr(a, name), getattr(b, name)
        assert set(x) == set(y), name
        for key in x:
            assert x[key].dtype == y[key].dtype, f"{name}/{key}"
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"{name}/{key}")


@pytest.fixture
def episodes() -> list[Episode]:
    return [make_episode(seed) for seed in (3, 7, 11, 12, 20)]


@pytest.fixture
def dataset(tmp_path, episodes) -> Path:
    parts = [write_part(tmp_path / "parts", ep) for ep in episodes]
    return merge_parts(tmp_path / "buttons.hdf5", parts, root_attrs=ROOT_ATTRS)


def test_parts_merge_round_trip(tmp_path, episodes, dataset):
    parts, failures = scan_parts(tmp_path / "parts")
    assert list(parts) == [ep.seed for ep in episodes] and failures == {}
    assert parts[7].name == "seed_000000007.hdf5"
    assert not list(tmp_path.glob(".*tmp-*")) and not list((tmp_path / "parts").glob(".*"))  # no temp files left

    for i, ep in enumerate(episodes):
        assert_episode_equal(read_episode(dataset, i), ep)
        assert_episode_equal(read_episode(dataset, f"demo_{i}"), ep)
    lean = read_episode(dataset, 0, load_images=False)
    assert set(lean.obs) == {"joint_state", "eef_pose", "object_state", "time"}

    with h5py.File(dataset, "r") as f:
        a = f["data"].attrs
        assert a["task"] == "buttons" and a["num_demos"] == 5 and a["total"] == 5 * T
        assert a["control_freq"] == CONTROL_FREQ and a["wrench_freq"] == WRENCH_FREQ
        assert a["note"] == "test" and '"expert": "scripted"' in a["generator"]
        assert "fmvla_version" in a and "created" in a and '"horizon": 400' in a["env_kwargs"]
        img = f["data/demo_0/obs/head_rgb"]
        assert img.compression == "gzip" and img.chunks == (1, 8, 8, 3)
        train = [n.decode() for n in f["mask/train"][()]]
        valid = [n.decode() for n in f["mask/valid"][()]]
    assert len(valid) == 1 and sorted(train + valid) == [f"demo_{i}" for i in range(5)]


def test_split_is_deterministic(tmp_path, episodes):
    parts = [write_part(tmp_path / "parts", ep) for ep in episodes]
    masks = []
    for name in ("a.hdf5", "b.hdf5"):
        out = merge_parts(tmp_path / name, parts, root_attrs=ROOT_ATTRS, valid_fraction=0.4, split_seed=5)
        with h5py.File(out, "r") as f:
            masks.append((f["mask/train"][()].tolist(), f["mask/valid"][()].tolist()))
    assert masks[0] == masks[1] and len(masks[0][1]) == 2


def test_write_episodes_keeps_names_and_masks(tmp_path, episodes):
    names = [f"demo_{ep.seed}" for ep in episodes]
    out = write_episodes(tmp_path / "w.hdf5", iter(episodes), root_attrs=ROOT_ATTRS, names=names,
                         masks={"train": names[:3], "valid": names[3:]})
    for name, ep in zip(names, episodes):
        assert_episode_equal(read_episode(out, name), ep)
    with h5py.File(out, "r") as f:
        assert [n.decode() for n in f["mask/valid"][()]] == names[3:] and f["data"].attrs["num_demos"] == 5
    with pytest.raises(ValueError, match=r"masks name demos that were not written: \['demo_99'\]"):
        write_episodes(tmp_path / "bad.hdf5", episodes, root_attrs=ROOT_ATTRS, names=names,
                       masks={"train": names, "valid": ["demo_99"]})
    assert not (tmp_path / "bad.hdf5").exists() and not list(tmp_path.glob(".*tmp-*"))


def test_merge_requires_root_attrs(tmp_path, episodes):
    part = write_part(tmp_path / "parts", episodes[0])
    attrs = {k: v for k, v in ROOT_ATTRS.items() if k != "wrench_freq"}
    with pytest.raises(ValueError, match="wrench_freq"):
        merge_parts(tmp_path / "x.hdf5", [part], root_attrs=attrs)
    assert not (tmp_path / "x.hdf5").exists()


def test_validate_good_file(dataset):
    s = validate_dataset(dataset)
    assert s["task"] == "buttons" and s["num_demos"] == 5 and s["total_steps"] == 5 * T
    assert s["wrench_samples"] == 5 * (1 + SUB * (T - 1))
    assert s["train"] == 4 and s["valid"] == 1
    assert s["targets"] == {1: 2, 2: 1, 3: 2}  # seeds 3, 7, 11, 12, 20 -> 1 + seed % 3 presses
    assert s["duration_s"]["mean"] == pytest.approx(T / CONTROL_FREQ)
    assert s["cameras"] == ["head", "right_wrist"]
    assert s["obs"]["joint_state"] == (16,) and s["obs"]["head_rgb"] == (8, 8, 3)
    assert s["events"]["click"] == pytest.approx(10 / 5)
    text = format_summary(s)
    assert "buttons" in text and "click" in text and "head_rgb" in text


def test_validate_truncated_file(dataset):
    size = dataset.stat().st_size
    with open(dataset, "r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(DatasetError, match="buttons.hdf5.*(truncated|not a valid HDF5)"):
        validate_dataset(dataset)


def test_validate_not_hdf5_and_missing(tmp_path):
    bogus = tmp_path / "bogus.hdf5"
    bogus.write_bytes(b"this is not hdf5" * 100)
    with pytest.raises(DatasetError, match="bogus.hdf5.*not a valid HDF5"):
        validate_dataset(bogus)
    with pytest.raises(DatasetError, match="nope.hdf5: no such file"):
        validate_dataset(tmp_path / "nope.hdf5")


def test_validate_missing_key(dataset):
    with h5py.File(dataset, "r+") as f:
        del f["data/demo_1/wrench/right"]
    with pytest.raises(DatasetError, match="demo_1 is missing 'wrench/right'"):
        validate_dataset(dataset)


def test_validate_nan_wrench(dataset):
    with h5py.File(dataset, "r+") as f:
        f["data/demo_2/wrench/left"][17, 3] = np.nan
    with pytest.raises(DatasetError, match=r"demo_2 'wrench/left'.*sample 17"):
        validate_dataset(dataset)


def test_validate_bad_obs_index(dataset):
    with h5py.File(dataset, "r+") as f:
        f["data/demo_0/wrench/obs_index"][10] = 0
    with pytest.raises(DatasetError, match="demo_0 'wrench/obs_index' decreases at step 10"):
        validate_dataset(dataset)


def test_scan_parts_cleans_temp_and_drops_corrupt(tmp_path, episodes):
    parts_dir = tmp_path / "parts"
    write_part(parts_dir, episodes[0])
    stale = parts_dir / f".seed_000000005.hdf5.tmp-{os.getpid()}"  # left behind by a killed writer
    stale.write_bytes(b"half an episode")
    corrupt = parts_dir / "seed_000000009.hdf5"
    corrupt.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 50)
    with h5py.File(parts_dir / "seed_000000010.hdf5", "w") as f:
        f.create_group("something_else")

    with pytest.warns(UserWarning) as record:
        parts, failures = scan_parts(parts_dir)
    messages = " ".join(str(w.message) for w in record)
    assert "seed_000000009.hdf5" in messages and "seed_000000010.hdf5" in messages
    assert list(parts) == [episodes[0].seed] and failures == {}
    assert not stale.exists() and not corrupt.exists()
    assert not (parts_dir / "seed_000000010.hdf5").exists()


def test_record_failure(tmp_path, episodes):
    parts_dir = tmp_path / "parts"
    write_part(parts_dir, episodes[0])
    path = record_failure(parts_dir, 42, "timeout", {"steps": 400, "clicks": np.int64(2)})
    assert path.name == "failed_000000042.json"
    parts, failures = scan_parts(parts_dir)
    assert list(parts) == [episodes[0].seed]
    assert failures[42]["reason"] == "timeout" and failures[42]["info"] == {"steps": 400, "clicks": 2}


def test_plot_demo_wrench(dataset, tmp_path):
    out = plot_demo_wrench(dataset, 1)
    assert out == tmp_path / "buttons_demo_1_fnorm.png"
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    custom = plot_demo_wrench(
        dataset, "demo_0", channel="tz", arm="left", events=["click"], out=tmp_path / "plots" / "x.png"
    )
    assert custom.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="fnorm"):
        plot_demo_wrench(dataset, 0, channel="fw")
