"""experiments/run_cell.sh and run_vae.sh refuse what they cannot run before they generate or train anything."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from fmvla.paths import REPO_ROOT

SCRIPT = REPO_ROOT / "experiments" / "run_cell.sh"


def _run(tmp_path: Path, *args: str, env: dict | None = None, script: str = "run_cell.sh") -> subprocess.CompletedProcess:
    # a copy of the scripts in an empty checkout-shaped folder: nothing they could generate or train exists there
    (tmp_path / "experiments").mkdir(exist_ok=True)
    for name in ("run_cell.sh", "run_vae.sh", "sim_data.sh"):
        shutil.copy(SCRIPT.parent / name, tmp_path / "experiments" / name)
    return subprocess.run(["bash", str(tmp_path / "experiments" / script), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin", **(env or {})})


def test_unknown_task_row_and_missing_vae_are_named(tmp_path):
    proc = _run(tmp_path, "kitchen", "pi05")
    assert proc.returncode == 2 and "unknown task 'kitchen'" in proc.stderr
    proc = _run(tmp_path, "cups", "pi06")
    assert proc.returncode == 2 and "unknown row 'pi06'" in proc.stderr
    proc = _run(tmp_path, "cups", "fm_vla")
    assert proc.returncode != 0 and "fm_vla needs FORCE_VAE" in proc.stderr and "run_vae.sh force" in proc.stderr
    proc = _run(tmp_path, "wipe", "state_only")
    assert proc.returncode != 0 and "state_only needs STATE_VAE" in proc.stderr
    proc = _run(tmp_path, "buttons")
    assert proc.returncode != 0 and "usage: experiments/run_cell.sh TASK ROW" in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()  # nothing was started


def test_an_archived_cell_is_not_run_again(tmp_path):
    (tmp_path / "experiments" / "cells" / "cups" / "pi05_seed1").mkdir(parents=True)
    proc = _run(tmp_path, "cups", "pi05", "1")
    assert proc.returncode == 0 and "pi05_seed1 exists: this cell is done" in proc.stdout
    assert not (tmp_path / "data").exists()


def test_a_step_budget_is_checked_and_kept_apart(tmp_path):
    proc = _run(tmp_path, "cups", "fm_gru", "0", env={"STEPS": "18k"})
    assert proc.returncode == 2 and "STEPS='18k' is not a positive step count" in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()
    # the clock-budgeted cell of the same row and seed does not count as the step-budgeted one: the script goes
    # on to the dataset (sim_data.sh's ensure_data, which this empty folder cannot run), and back
    (tmp_path / "experiments" / "cells" / "cups" / "fm_gru_seed0").mkdir(parents=True)
    proc = _run(tmp_path, "cups", "fm_gru", "0", env={"STEPS": "18000"})
    assert proc.returncode != 0 and "exists" not in proc.stdout and "sim_data.sh" in proc.stderr
    (tmp_path / "experiments" / "cells" / "cups" / "fm_gru_seed0").rmdir()
    (tmp_path / "experiments" / "cells_steps" / "cups" / "fm_gru_seed0_steps18000").mkdir(parents=True)
    proc = _run(tmp_path, "cups", "fm_gru", "0")
    assert proc.returncode != 0 and "exists" not in proc.stdout and "sim_data.sh" in proc.stderr
    proc = _run(tmp_path, "cups", "fm_gru", "0", env={"STEPS": "18000"})
    assert proc.returncode == 0 and "cells_steps/cups/fm_gru_seed0_steps18000 exists" in proc.stdout


def test_run_vae_names_an_unknown_vae_before_anything_starts(tmp_path):
    proc = _run(tmp_path, "torque", script="run_vae.sh")
    assert proc.returncode == 2 and "unknown VAE 'torque' (force, state)" in proc.stderr
    proc = _run(tmp_path, script="run_vae.sh")
    assert proc.returncode != 0 and "usage: experiments/run_vae.sh force|state" in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()


def test_extra_overrides_need_a_variant_name_and_are_kept_apart(tmp_path):
    vae = {"FORCE_VAE": "/nonexistent/vae.ckpt"}
    proc = _run(tmp_path, "buttons", "fm_vla", "0", "data.memory_cache_draws=4", env=vae)
    assert proc.returncode == 2 and "need VARIANT=<name>" in proc.stderr and "data.memory_cache_draws=4" in proc.stderr
    proc = _run(tmp_path, "buttons", "fm_vla", "0", "data.memory_cache_draws=4", env={**vae, "VARIANT": "cache 4"})
    assert proc.returncode == 2 and "need VARIANT=<name>" in proc.stderr
    proc = _run(tmp_path, "buttons", "fm_vla", "0", env={**vae, "VARIANT": "cache4"})
    assert proc.returncode == 2 and "VARIANT='cache4' without overrides" in proc.stderr
    proc = _run(tmp_path, "buttons", "pi05", "0", "hydra.run.dir=/tmp/x", env={"VARIANT": "moved"})
    assert proc.returncode == 2 and "'hydra.run.dir=/tmp/x' is set by the script itself" in proc.stderr
    proc = _run(tmp_path, "buttons", "pi05", "0", "data.files=[data/buttons_taps.hdf5]", env={"VARIANT": "taps"})
    assert proc.returncode == 2 and "no file data/buttons_taps.hdf5 (a variant's data is not generated here)" in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()
    # the recipe's cell of that row and seed is not the variant's: the script goes on to the dataset, and back
    (tmp_path / "experiments" / "cells" / "buttons" / "fm_vla_seed0").mkdir(parents=True)
    proc = _run(tmp_path, "buttons", "fm_vla", "0", "data.memory_cache_draws=4", env={**vae, "VARIANT": "cache4"})
    assert proc.returncode != 0 and "exists" not in proc.stdout and "sim_data.sh" in proc.stderr
    (tmp_path / "experiments" / "cells_variants" / "buttons" / "fm_vla_seed0_cache4").mkdir(parents=True)
    proc = _run(tmp_path, "buttons", "fm_vla", "0", "data.memory_cache_draws=4", env={**vae, "VARIANT": "cache4"})
    assert proc.returncode == 0 and "cells_variants/buttons/fm_vla_seed0_cache4 exists" in proc.stdout
