"""Dataset generation end to end: tiny real datasets, resume after a kill, re-rendering, bad files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from fmvla.cli import main as cli_main
from fmvla.data import store
from fmvla.data.generate import generate_dataset, parts_dir_for
from fmvla.data.rerender import render_env_kwargs, render_states
from fmvla.paths import REPO_ROOT
from fmvla.tasks.registry import make_env
from fmvla.tasks.rollout import record_episode


def test_generate_tiny_dataset_and_read_it_back(tiny_dataset):
    out, report = tiny_dataset
    assert report.succeeded == 3 and report.attempted == 3 + report.failed
    assert not parts_dir_for(out).exists()  # merged and cleaned up
    summary = store.validate_dataset(out)
    assert summary["num_demos"] == 3 and summary["train"] + summary["valid"] == 3
    with h5py.File(out) as f:
        data = f["data"]
        assert data.attrs["task"] == "buttons" and data.attrs["wrench_freq"] == 100
        assert "mask/train" in f and "mask/valid" in f
    for i in range(3):
        ep = store.read_episode(out, i)
        T = ep.num_steps
        assert ep.success and ep.events["click"].shape == (T,)
        assert len(ep.event_times["click"]) == ep.target  # only successful episodes are stored
        assert ep.instruction.startswith("Press the blue button")
        # 100 Hz wrench aligned to 20 Hz steps: 5 samples per step, obs t sees samples 0..5t.
        np.testing.assert_array_equal(ep.obs_wrench_index, 5 * np.arange(T))
        assert ep.wrench["right"].shape == (1 + 5 * T, 6) and ep.wrench_clean["left"].shape == (1 + 5 * T, 6)
        assert ep.states.shape[0] == T and ep.obs["joint_state"].shape == (T, 16)
        assert ep.env_kwargs["control_freq"] == 20 and "button_pos" in ep.layout


def test_generation_is_deterministic_per_seed(tiny_dataset, buttons_env_kwargs, buttons_expert_cfg):
    """A stored demo is reproduced exactly by re-running its seed: the dataset does not depend on workers."""
    from fmvla.tasks.rollout import record_expert_episode

    out, _ = tiny_dataset
    stored = store.read_episode(out, 1)
    env = make_env("buttons", **buttons_env_kwargs)
    again = record_expert_episode(env, task="buttons", seed=stored.seed, env_kwargs=buttons_env_kwargs,
                                  expert_config=buttons_expert_cfg)
    env.close()
    np.testing.assert_array_equal(again.actions, stored.actions)
    np.testing.assert_array_equal(again.wrench["right"], stored.wrench["right"])


def test_existing_complete_dataset_is_not_regenerated(tiny_dataset, buttons_env_kwargs):
    out, _ = tiny_dataset
    report = generate_dataset(task="buttons", out=out, num_demos=2, env_kwargs=buttons_env_kwargs, progress=False)
    assert report.already_complete
    with pytest.raises(FileExistsError, match="overwrite=true"):
        generate_dataset(task="buttons", out=out, num_demos=5, env_kwargs=buttons_env_kwargs, progress=False)


def _start_generation(tmp_path, num_demos: int, workers: int):
    """`generate.py` in its own session (a process group of its own), as a user starts it: (proc, out, parts)."""
    out = tmp_path / "buttons.hdf5"
    cmd = [sys.executable, str(REPO_ROOT / "generate.py"), f"num_demos={num_demos}", f"workers={workers}",
           f"out={out}", "progress=false", f"hydra.run.dir={tmp_path / 'hydra'}"]
    # Ctrl-C handled as in a terminal, also when the suite itself runs as a background job (which ignores it)
    proc = subprocess.Popen(cmd, cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return proc, out, parts_dir_for(out)


def _wait_for_a_part(proc, parts, timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not list(parts.glob("seed_*.hdf5")):
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)


def test_resume_after_killed_run_keeps_finished_episodes(tmp_path, buttons_env_kwargs, buttons_expert_cfg):
    proc, out, parts = _start_generation(tmp_path, num_demos=3, workers=1)
    _wait_for_a_part(proc, parts)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole group: the spawned worker dies too
    proc.wait()
    finished_before = sorted(parts.glob("seed_*.hdf5"))
    assert finished_before and not out.exists()  # nothing half-written is readable as a dataset
    kept = {p.name: p.stat().st_mtime_ns for p in finished_before}

    report = generate_dataset(task="buttons", out=out, num_demos=3, env_kwargs=buttons_env_kwargs,
                              expert_config=buttons_expert_cfg, workers=1, progress=False)
    assert report.resumed_parts >= len(kept)
    summary = store.validate_dataset(out)
    assert summary["num_demos"] == 3
    with h5py.File(out) as f:
        seeds = sorted(int(f["data"][d].attrs["seed"]) for d in store.demo_names(f["data"]))
    assert seeds[: len(kept)] == sorted(int(n[5:14]) for n in kept)


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_generation_workers_exit_when_the_parent_is_killed(tmp_path):
    """kill -9 of generate.py alone (not its group): its pool workers must not live on."""
    proc, out, _ = _start_generation(tmp_path, num_demos=6, workers=2)
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline and len(workers) < 2:
        assert proc.poll() is None, proc.stderr.read().decode()
        workers = {p for p in _descendants(proc.pid)
                   if "spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace")}
        time.sleep(0.2)
    assert len(workers) >= 2, "the pool workers never started"
    time.sleep(3.0)  # let them build their envs and start an episode
    everyone = _descendants(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(p) for p in everyone):
        time.sleep(0.2)
    left = [p for p in everyone if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes of the killed run still running: {left}"
    assert not out.exists()


def test_ctrl_c_stops_generation_promptly_and_the_rerun_continues(tmp_path, buttons_env_kwargs, buttons_expert_cfg):
    """SIGINT to the run's process group, as Ctrl-C in a terminal sends it."""
    proc, out, parts = _start_generation(tmp_path, num_demos=3, workers=2)
    _wait_for_a_part(proc, parts)
    everyone = _descendants(proc.pid) | {proc.pid}
    interrupted_at = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("generate.py did not stop within 30 s of Ctrl-C") from None
    stderr = proc.stderr.read().decode()
    assert proc.returncode != 0 and time.monotonic() - interrupted_at < 30
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr[-2000:]
    time.sleep(1.0)
    assert not [p for p in everyone if _alive(p)]
    assert not out.exists()  # nothing half-written is readable as a dataset
    done, _ = store.scan_parts(parts)
    assert done and len(done) < 3  # it stopped early, and every part left is complete

    report = generate_dataset(task="buttons", out=out, num_demos=3, env_kwargs=buttons_env_kwargs,
                              expert_config=buttons_expert_cfg, workers=2, progress=False)
    assert report.resumed_parts >= len(done) and store.validate_dataset(out)["num_demos"] == 3


def test_rerendered_images_equal_live_rendered(buttons_env_kwargs):
    kwargs = render_env_kwargs(dict(buttons_env_kwargs, horizon_s=0.6), height=48, width=48)
    env = make_env("buttons", **kwargs)
    rng = np.random.default_rng(0)
    live = record_episode(env, lambda obs: rng.uniform(-1, 1, 14), task="buttons", seed=4, env_kwargs=kwargs)
    assert live.failure_reason == "timeout" and live.obs["head_rgb"].shape == (12, 48, 48, 3)
    other = make_env("buttons", **kwargs)  # a fresh env, as `fmvla rerender` would build
    again = render_states(other, seed=live.seed, target=live.target, layout=live.layout, states=live.states)
    for cam in ("head", "right_wrist", "left_wrist"):
        assert live.obs[f"{cam}_rgb"].std() > 5  # a real picture, not a blank frame
        np.testing.assert_array_equal(again[f"{cam}_rgb"], live.obs[f"{cam}_rgb"])
    env.close()
    other.close()


def test_rerender_command_adds_images_at_a_new_size(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    dst = tmp_path / "buttons_32.hdf5"
    assert cli_main(["rerender", str(out), "--out", str(dst), "--size", "32", "--cameras", "head"]) == 0
    summary = store.validate_dataset(dst)
    assert summary["obs"]["head_rgb"] == (32, 32, 3) and summary["cameras"] == ["head"]


def test_inspect_and_plot_commands(tiny_dataset, tmp_path, capsys):
    out, _ = tiny_dataset
    assert cli_main(["inspect", str(out)]) == 0
    assert "click" in capsys.readouterr().out
    png = tmp_path / "demo.png"
    assert cli_main(["plot", str(out), "--demo", "0", "--channel", "fz", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_corrupt_and_incomplete_files_get_clear_errors(tiny_dataset, tmp_path, capsys):
    out, _ = tiny_dataset
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(Path(out).read_bytes()[: Path(out).stat().st_size // 3])
    assert cli_main(["inspect", str(truncated)]) == 2
    assert "truncated.hdf5" in capsys.readouterr().err

    missing_key = tmp_path / "missing.hdf5"
    missing_key.write_bytes(Path(out).read_bytes())
    with h5py.File(missing_key, "r+") as f:
        del f["data/demo_2/wrench/left"]
    with pytest.raises(store.DatasetError, match=r"missing\.hdf5.*demo_2.*wrench/left"):
        store.validate_dataset(missing_key)
    with pytest.raises(store.DatasetError, match="no such file"):
        store.validate_dataset(tmp_path / "nope.hdf5")


@pytest.mark.parametrize("key, value, error", [
    ("actions", lambda a: np.full(a.shape, b"x", dtype="S1"), r"'actions' has dtype \|S1, expected floating point"),
    ("actions", lambda a: a.astype(np.int64), r"'actions' has dtype int64, expected floating point"),
    ("wrench/right", lambda a: a.astype(np.int32), r"'wrench/right' has dtype int32"),
    ("obs/joint_state", lambda a: np.where(np.arange(len(a))[:, None] == 4, np.nan, a),
     r"'obs/joint_state' has NaN/inf at sample 4"),
    ("obs/object_state", lambda a: np.where(np.arange(len(a))[:, None] == 2, np.inf, a),
     r"'obs/object_state' has NaN/inf at sample 2"),
])
def test_wrong_dtypes_and_non_finite_observations_are_named(tiny_dataset, tmp_path, capsys, key, value, error):
    """A string array used to crash the validator with a raw TypeError; NaN observations passed inspect
    and were only caught by Stage 2."""
    out, _ = tiny_dataset
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(Path(out).read_bytes())
    with h5py.File(bad, "r+") as f:
        arr = f[f"data/demo_1/{key}"][()]
        del f[f"data/demo_1/{key}"]
        f[f"data/demo_1/{key}"] = value(arr)
    with pytest.raises(store.DatasetError, match=r"bad\.hdf5: demo_1 " + error):
        store.validate_dataset(bad)
    assert cli_main(["inspect", str(bad)]) == 2
    assert "demo_1" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("task", ["wipe", "cups"])
def test_other_tasks_generate_tiny_datasets(task, tmp_path):
    from fmvla.config import task_env_and_expert_kwargs

    env_kwargs, expert_cfg = task_env_and_expert_kwargs(task)
    out = tmp_path / f"{task}.hdf5"
    report = generate_dataset(task=task, out=out, num_demos=1, env_kwargs=env_kwargs, expert_config=expert_cfg,
                              workers=1, progress=False)
    assert report.succeeded == 1
    summary = store.validate_dataset(out)
    assert summary["task"] == task and summary["num_demos"] == 1
    ep = store.read_episode(out, 0)
    assert ep.success and ep.events  # the task's ground-truth event counters are stored per step
    png = tmp_path / "plot.png"
    assert cli_main(["plot", str(out), "--out", str(png)]) == 0 and png.stat().st_size > 5000
