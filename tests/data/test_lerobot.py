"""LeRobot v3 interop: `fmvla export-lerobot` / `import-lerobot` on real generated demos, read back by
LeRobot's own LeRobotDataset (package lerobot-dataset, in .venv-lerobot: `make lerobot-env`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import tiny_stage1_overrides

from fmvla.data.lerobot import SIDECAR, lerobot_python, stream_from_windows, wrench_windows
from fmvla.data.store import DatasetError, read_episode, validate_dataset, write_episodes
from fmvla.shapes import WRENCH_NAMES


@pytest.fixture(scope="module")
def lerobot_py() -> Path:
    python = lerobot_python()
    if not python.is_file():
        pytest.fail(f"{python} is missing: `make lerobot-env` creates it (`make test` does)")
    return python


def fmvla_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fmvla.cli", *args], capture_output=True, text=True, timeout=900,
                          env={**os.environ, **(env or {})})


def run_lerobot(python: Path, code: str, *args) -> str:
    """Run `code` in the LeRobot venv (with this checkout's fmvla on the path); its stdout."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2]), "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([str(python), "-c", code, *map(str, args)], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-4000:]
    return r.stdout


def test_wrench_windows_round_trip_and_name_a_bad_clock():
    stream = np.arange(5 * 4 + 1, dtype=np.float32)[:, None] * np.ones((1, 12), np.float32)  # T = 4 obs, S = 5
    windows, tail = wrench_windows(stream, np.arange(4) * 5, 5)
    assert windows.shape == (4, 5, 12) and tail.shape == (5, 12)
    assert (windows[0] == 0).all()  # frame 0: its one sample, repeated
    np.testing.assert_array_equal(windows[2, :, 0], [6, 7, 8, 9, 10])  # the 5 samples ending at obs 2 (sample 10)
    back, index = stream_from_windows(windows, tail)
    np.testing.assert_array_equal(back, stream)
    np.testing.assert_array_equal(index, [0, 5, 10, 15])
    one, none = wrench_windows(stream[:1], np.zeros(1, dtype=np.int64), 5)  # one frame, nothing after it
    assert one.shape == (1, 5, 12) and none.shape == (0, 12)
    np.testing.assert_array_equal(stream_from_windows(one)[0], stream[:1])
    per_frame, _ = wrench_windows(stream[:4], np.arange(4), 1)  # S = 1: one sample a frame
    np.testing.assert_array_equal(stream_from_windows(per_frame)[0], stream[:4])
    with pytest.raises(DatasetError, match="demo_3 'wrench': obs 2 has sample 11, expected 10"):
        wrench_windows(stream, np.array([0, 5, 11, 15]), 5, "demo_3 'wrench'")


READ_WITH_LEROBOT = """
import json, sys
from fmvla.data.lerobot import require_lerobot
ds = require_lerobot()("fmvla/test", root=sys.argv[1])
frame, first = ds[int(sys.argv[2])], ds[0]
print(json.dumps({"first_wrench": first["observation.wrench"].tolist(), "episodes": ds.num_episodes, "frames": ds.num_frames, "fps": ds.fps, "task": frame["task"],
                  "episode_index": int(frame["episode_index"]), "frame_index": int(frame["frame_index"]),
                  "lengths": [int(e["length"]) for e in ds.meta.episodes],
                  "shapes": {k: list(v.shape) for k, v in frame.items() if hasattr(v, "shape")},
                  "wrench": frame["observation.wrench"].tolist(), "effort": frame["observation.effort"].tolist()}))
"""


def assert_same_episode(a, b, images_exact: bool = True) -> None:
    for key in ("actions", "states", "wrench_time", "obs_wrench_index"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    for arm in a.wrench:
        np.testing.assert_array_equal(a.wrench[arm], b.wrench[arm], err_msg=f"wrench {arm}")
        np.testing.assert_array_equal(a.wrench_clean[arm], b.wrench_clean[arm], err_msg=f"wrench_clean {arm}")
    assert sorted(a.obs) == sorted(b.obs)
    for key in a.obs:
        if key == "time":  # the sim clock's t / fps, to the last bit or two
            np.testing.assert_allclose(a.obs[key], b.obs[key], rtol=0, atol=1e-9)
        elif key.endswith("_rgb") and not images_exact:
            assert a.obs[key].shape == b.obs[key].shape
            assert np.abs(a.obs[key].astype(int) - b.obs[key].astype(int)).mean() < 8, key
        else:
            np.testing.assert_array_equal(a.obs[key], b.obs[key], err_msg=key)
    assert sorted(a.events) == sorted(b.events)
    for key in a.events:
        np.testing.assert_array_equal(a.events[key], b.events[key], err_msg=key)
        np.testing.assert_array_equal(a.event_times[key], b.event_times[key], err_msg=key)
    assert (a.instruction, a.seed, a.target, a.success, a.env_kwargs, a.layout) == (
        b.instruction, b.seed, b.target, b.success, b.env_kwargs, b.layout)


def masks(path) -> dict[str, set[str]]:
    with h5py.File(path, "r") as f:
        return {k: {n.decode() for n in f["mask"][k][()]} for k in ("train", "valid")}


def test_export_is_a_lerobot_v3_dataset_and_imports_back_exactly(tiny_rgb_dataset, lerobot_py, tmp_path):
    out = tmp_path / "buttons_lerobot"
    r = fmvla_cli("export-lerobot", str(tiny_rgb_dataset), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-4000:]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    feats = info["features"]
    assert feats["observation.wrench"]["shape"] == [5, 12] and feats["observation.effort"]["names"] == list(WRENCH_NAMES)
    assert feats["observation.images.head"]["dtype"] == "image" and feats["observation.images.head"]["shape"] == [64, 64, 3]
    assert {"sim.state", "sim.events.click", "sim.wrench_clean"} <= set(feats)
    stats = json.loads((out / "meta/stats.json").read_text())
    for key in ("action", "observation.state", "observation.wrench", "observation.effort"):
        assert {"q01", "q99", "mean", "std"} <= set(stats[key]), key
    assert sorted(info["splits"]) == ["train", "valid"]
    sidecar = json.loads((out / SIDECAR).read_text())
    order = [e["demo"] for e in sidecar["episodes"]]
    src_masks = masks(tiny_rgb_dataset)
    n_train = int(info["splits"]["train"].split(":")[1])
    assert set(order[:n_train]) == src_masks["train"] and set(order[n_train:]) == src_masks["valid"]

    # LeRobot's own loader reads it: frame 7 of the second episode
    first = read_episode(tiny_rgb_dataset, order[0], load_images=False)
    seen = json.loads(run_lerobot(lerobot_py, READ_WITH_LEROBOT, out, first.num_steps + 7))
    assert seen["episodes"] == 3 and seen["fps"] == 20 and (seen["episode_index"], seen["frame_index"]) == (1, 7)
    second = read_episode(tiny_rgb_dataset, order[1])
    assert seen["lengths"][:2] == [first.num_steps, second.num_steps]
    assert seen["frames"] == validate_dataset(tiny_rgb_dataset)["total_steps"]
    assert seen["task"] == second.instruction
    assert seen["shapes"]["action"] == [14] and seen["shapes"]["observation.state"] == [16]
    assert seen["shapes"]["observation.eef_pose"] == [14] and seen["shapes"]["observation.environment_state"] == [7]
    assert seen["shapes"]["observation.images.head"] == [3, 64, 64]
    window = np.concatenate([second.wrench["right"], second.wrench["left"]], axis=1)[31:36]  # samples 7*5-4 .. 7*5
    np.testing.assert_array_equal(np.asarray(seen["wrench"], dtype=np.float32), window)
    np.testing.assert_array_equal(np.asarray(seen["effort"], dtype=np.float32), window[-1])
    sample0 = np.concatenate([first.wrench["right"], first.wrench["left"]], axis=1)[0]
    np.testing.assert_array_equal(np.asarray(seen["first_wrench"], dtype=np.float32), np.tile(sample0, (5, 1)))

    back = tmp_path / "back.hdf5"
    r = fmvla_cli("import-lerobot", str(out), "--out", str(back))
    assert r.returncode == 0, r.stderr[-4000:]
    assert validate_dataset(back)["num_demos"] == 3
    assert masks(back) == src_masks
    for name in order:
        assert_same_episode(read_episode(tiny_rgb_dataset, name), read_episode(back, name))



IN_LEROBOT = """
import json, sys, warnings
from fmvla.data.lerobot import export_lerobot, import_lerobot
from fmvla.data.store import DatasetError

def attempt(call, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            call(*args, **kwargs)
            error = None
        except (DatasetError, ValueError, FileExistsError) as e:
            error = f"{type(e).__name__}: {e}"
    return {"error": error, "warnings": [str(w.message) for w in caught]}
"""


def test_video_export_decodes_back_to_the_frames(tiny_rgb_dataset, lerobot_py, tmp_path):
    out, back = tmp_path / "video", tmp_path / "video.hdf5"
    run_lerobot(lerobot_py, IN_LEROBOT + "export_lerobot(sys.argv[1], sys.argv[2], images='video', progress=False)\n"
                "import_lerobot(sys.argv[2], sys.argv[3])", tiny_rgb_dataset, out, back)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.images.head"]["dtype"] == "video" and info["video_path"]
    assert sorted(p.parent.parent.name for p in (out / "videos").rglob("*.mp4")) == [
        "observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist"]
    moving = own_closest = 0
    for i in range(3):
        src, got = read_episode(tiny_rgb_dataset, i), read_episode(back, i)
        assert_same_episode(src, got, images_exact=False)
        for cam in ("head_rgb", "right_wrist_rgb", "left_wrist_rgb"):
            a, b = src.obs[cam].astype(float), got.obs[cam].astype(float)
            err = lambda x, y: np.abs(x - y).mean(axis=(1, 2, 3))  # noqa: E731
            own, prev, nxt = err(a[1:-1], b[1:-1]), err(a[:-2], b[1:-1]), err(a[2:], b[1:-1])
            # where the scene moves before and after a frame, its decoded frame is nearest to it, not a neighbour
            busy = (err(a[1:-1], a[:-2]) > 1.5) & (err(a[2:], a[1:-1]) > 1.5)
            moving += int(busy.sum())
            own_closest += int(((own < prev) & (own < nxt))[busy].sum())
    assert moving >= 10 and own_closest >= 0.95 * moving, (moving, own_closest)


MAKE_FOREIGN = """
import sys
import numpy as np
from fmvla.data.lerobot import require_lerobot
root, action_dim = sys.argv[1], int(sys.argv[2])
feats = {"action": {"dtype": "float32", "shape": (action_dim,), "names": None},
         "observation.state": {"dtype": "float32", "shape": (16,), "names": None},
         "observation.effort": {"dtype": "float32", "shape": (12,), "names": None}}
ds = require_lerobot().create("someone/robot", fps=10, features=feats, root=root, robot_type="aloha", use_videos=False)
rng = np.random.default_rng(0)
for ep in range(3):
    for t in range(60):
        ds.add_frame({"action": rng.uniform(-1, 1, action_dim).astype(np.float32),
                      "observation.state": rng.standard_normal(16).astype(np.float32),
                      "observation.effort": (np.sin(t / 5 + ep) * np.arange(1, 13)).astype(np.float32),
                      "task": "wipe the table"})
    ds.save_episode()
ds.finalize()
"""


def test_a_lerobot_dataset_with_one_effort_vector_a_frame_trains_stage1(lerobot_py, tmp_path):
    from fmvla.config import compose_train_config
    from fmvla.training import run_training

    foreign, out = tmp_path / "foreign", tmp_path / "foreign.hdf5"
    again, again_back = tmp_path / "again", tmp_path / "again.hdf5"  # robot data goes out again (no sim.* keys)
    seen = json.loads(run_lerobot(lerobot_py, MAKE_FOREIGN + IN_LEROBOT + """
first = attempt(import_lerobot, sys.argv[1], sys.argv[3])
again = attempt(export_lerobot, sys.argv[3], sys.argv[4], progress=False)
back = attempt(import_lerobot, sys.argv[4], sys.argv[5])
print(json.dumps([first, again, back]))""", foreign, 14, out, again, again_back).splitlines()[-1])
    assert [step["error"] for step in seen] == [None, None, None], seen
    assert any("read as both wrists' F/T wrench" in w and "(10 Hz)" in w for w in seen[0]["warnings"]), seen[0]
    summary = validate_dataset(out)
    assert (summary["task"], summary["wrench_freq"], summary["num_demos"]) == ("aloha", 10.0, 3)
    assert summary["train"] == 2 and summary["valid"] == 1  # no valid split named: valid_fraction
    ep = read_episode(out, 1)
    assert ep.instruction == "wipe the table" and ep.wrench["right"].shape == (60, 6)
    np.testing.assert_array_equal(ep.wrench["left"][7], (np.sin(7 / 5 + 1) * np.arange(7, 13)).astype(np.float32))

    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(
        out, "data.steps_per_epoch=2", "trainer.max_steps=2", "model.decode_frames=16")], tmp_path / "stage1")
    assert Path(run_training(cfg)["last_checkpoint"]).is_file()

    assert not [k for k in json.loads((again / "meta/info.json").read_text())["features"] if k.startswith("sim.")]
    for i in range(3):
        a, b = read_episode(out, i), read_episode(again_back, i)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.wrench["right"], b.wrench["right"])


def test_bad_inputs_name_the_problem_and_a_failed_export_leaves_nothing(tiny_dataset, lerobot_py, tmp_path):
    episodes = [read_episode(tiny_dataset[0], i) for i in range(3)]
    episodes[2].events = {}  # the third demo lacks the first's event stream: the export stops there
    with h5py.File(tiny_dataset[0], "r") as f:
        root = {k: v for k, v in f["data"].attrs.items() if k not in ("total", "num_demos", "created", "fmvla_version")}
    work = tmp_path / "work"
    write_episodes(work / "mixed.hdf5", episodes, root_attrs=root, masks={"train": ["demo_0", "demo_1", "demo_2"]})
    (work / "notes").mkdir()
    empty = tmp_path / "empty"
    empty.mkdir()
    seen = json.loads(run_lerobot(lerobot_py, MAKE_FOREIGN + IN_LEROBOT + """
from pathlib import Path
work, empty = Path(sys.argv[3]), Path(sys.argv[4])
print(json.dumps({
    "seven": attempt(import_lerobot, sys.argv[1], work / "seven.hdf5"),
    "not_lerobot": attempt(import_lerobot, empty, work / "x.hdf5"),
    "mixed": attempt(export_lerobot, work / "mixed.hdf5", work / "mixed_lerobot", progress=False),
    "notes": attempt(export_lerobot, sys.argv[5], work / "notes", overwrite=True, progress=False),
    "exists": attempt(export_lerobot, sys.argv[5], work / "notes", progress=False)}))""",
        tmp_path / "seven", 7, work, empty, tiny_dataset[0]).splitlines()[-1])
    assert "'action' has shape (7,), expected (14,)" in seen["seven"]["error"]
    assert "no meta/info.json" in seen["not_lerobot"]["error"] and str(empty) in seen["not_lerobot"]["error"]
    assert "demo_2 has other keys or shapes than demo_0" in seen["mixed"]["error"]
    assert "not a LeRobot dataset folder" in seen["notes"]["error"] and "exists" in seen["exists"]["error"]
    assert sorted(p.name for p in work.iterdir()) == ["mixed.hdf5", "notes"]  # no half dataset, no temp folder

    r = fmvla_cli("import-lerobot", str(empty), "--out", str(tmp_path / "x.hdf5"))  # through the CLI: one line, rc 2
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "no meta/info.json" in r.stderr
    r = fmvla_cli("export-lerobot", str(tmp_path / "none.hdf5"), "--out", str(tmp_path / "o"),
                  env={"FMVLA_LEROBOT_PYTHON": str(tmp_path / "no-python")})
    assert r.returncode == 2 and "make lerobot-env" in r.stderr and "no-python" in r.stderr
    r = fmvla_cli("export-lerobot", str(tmp_path / "none.hdf5"), "--out", str(tmp_path / "o"),
                  env={"FMVLA_LEROBOT_PYTHON": sys.executable})  # a Python without LeRobot: one clear error, no loop
    assert r.returncode == 2 and "lerobot-dataset 0.4.4" in r.stderr and "make lerobot-env" in r.stderr
