"""Known errors at the entry points: bad config values name their full key, and a known error (bad data,
bad value, missing file) prints one line and exits 2 instead of a Hydra traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fmvla.config import compose_train_config
from fmvla.paths import REPO_ROOT
from fmvla.training import check_value_types


@pytest.mark.parametrize("override, node, message", [
    ("data.batch_size=abc", "data", "data.batch_size='abc': expected an integer"),
    ("trainer.max_steps=-5x", "trainer", "trainer.max_steps='-5x': expected an integer"),
    ("trainer.gradient_clip_val=strong", "trainer", "trainer.gradient_clip_val='strong': expected a number"),
    ("data.prepad_sigma=wide", "data", "data.prepad_sigma='wide': expected a number"),
])
def test_a_bad_config_value_names_its_full_key_and_the_expected_type(tmp_path, override, node, message):
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", override], output_dir=tmp_path)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check_value_types(cfg[node])


def test_good_values_pass_the_type_check(tmp_path):
    cfg = compose_train_config(["+experiment=paper/fm_vla", "+preset=sim", "obs=lowdim", "data.batch_size=4",
                                "trainer.max_steps=7"], output_dir=tmp_path)
    for node in ("data", "model", "trainer"):
        check_value_types(cfg[node])  # raises on a false alarm


def _train(tmp_path, *overrides, env=None):
    return subprocess.run([sys.executable, str(REPO_ROOT / "train.py"), "+experiment=vae_stage1_cpu",
                           f"paths.data_dir={tmp_path / 'nodata'}", f"hydra.run.dir={tmp_path / 'run'}",
                           "logger=none", *overrides], cwd=tmp_path, capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)


def test_known_errors_print_one_line_and_exit_2(tmp_path):
    bad_value = _train(tmp_path, "trainer.max_steps=-5x")
    assert bad_value.returncode == 2, bad_value.stderr
    assert "Traceback" not in bad_value.stderr
    error_lines = [line for line in bad_value.stderr.splitlines() if line.startswith("error: ")]
    assert error_lines == ["error: trainer.max_steps='-5x': expected an integer  (traceback: HYDRA_FULL_ERROR=1)"]

    full = _train(tmp_path, env={"HYDRA_FULL_ERROR": "1"})  # a missing data file, with the traceback asked for
    assert full.returncode != 0 and "Traceback" in full.stderr and "FileNotFoundError" in full.stderr


def test_the_wrapper_turns_known_errors_and_ctrl_c_into_one_line(capsys, monkeypatch):
    from fmvla.entry import EXIT_INTERRUPTED, EXIT_KNOWN_ERROR, report_known_errors

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)

    def fail(error):
        raise error

    for error, code, line in ((FileNotFoundError("data: x.hdf5 does not exist"), EXIT_KNOWN_ERROR,
                               "error: data: x.hdf5 does not exist"),
                              (KeyError("memory.name"), EXIT_KNOWN_ERROR, "error: memory.name"),
                              (KeyboardInterrupt(), EXIT_INTERRUPTED, "interrupted (Ctrl-C)")):
        with pytest.raises(SystemExit) as exit_info:
            report_known_errors(fail)(error)
        assert exit_info.value.code == code
        err = capsys.readouterr().err
        assert err.startswith(line) and err.count("\n") == 1
    with pytest.raises(RuntimeError):  # an unexpected error keeps its traceback
        report_known_errors(fail)(RuntimeError("bug"))


@pytest.mark.parametrize("task", ["buttons", "wipe", "cups"])
def test_a_task_recipe_preset_composes_for_its_task_and_is_refused_for_another(tmp_path, task):
    from fmvla.training import check_preset_task

    cfg = compose_train_config(["+experiment=diagnostic/event_oracle", f"task={task}", f"+preset=sim_{task}"],
                               output_dir=tmp_path)
    assert cfg.preset_task == task and cfg.obs.kind == "lowdim" and cfg.torch_threads == 1  # the sim preset's
    assert cfg.trainer.max_steps == 100000 and cfg.trainer.max_time == "00:01:00:00"  # the preset's over sim's
    assert cfg.callbacks.weight_ema.decay == (0.995 if task == "buttons" else 0.999)
    for node in ("data", "model", "trainer", "evaluation"):
        check_value_types(cfg[node])
    check_preset_task(cfg)  # its own task passes
    other = "cups" if task != "cups" else "wipe"
    wrong = compose_train_config(["+experiment=diagnostic/event_oracle", f"task={other}", f"+preset=sim_{task}"],
                                 output_dir=tmp_path)
    with pytest.raises(ValueError, match=f"preset_task='{task}'.*task='{other}'.*sim_{other}"):
        check_preset_task(wrong)


def test_a_mismatched_recipe_preset_stops_train_py_before_any_data_is_read(tmp_path):
    run = subprocess.run([sys.executable, str(REPO_ROOT / "train.py"), "+experiment=diagnostic/event_oracle",
                          "task=buttons", "+preset=sim_cups", f"paths.data_dir={tmp_path / 'nodata'}",
                          f"hydra.run.dir={tmp_path / 'run'}", "logger=none"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 2 and "preset_task='cups'" in run.stderr and "Traceback" not in run.stderr, run.stderr
