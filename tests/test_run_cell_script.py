"""experiments/run_cell.sh refuses what it cannot run before it generates or trains anything."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from fmvla.paths import REPO_ROOT

SCRIPT = REPO_ROOT / "experiments" / "run_cell.sh"


def _run(tmp_path: Path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    # a copy of the script in an empty checkout-shaped folder: nothing it could generate or train exists there
    (tmp_path / "experiments").mkdir(exist_ok=True)
    shutil.copy(SCRIPT, tmp_path / "experiments" / "run_cell.sh")
    return subprocess.run(["bash", str(tmp_path / "experiments" / "run_cell.sh"), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin", **(env or {})})


def test_unknown_task_row_and_missing_vae_are_named(tmp_path):
    proc = _run(tmp_path, "kitchen", "pi05")
    assert proc.returncode == 2 and "unknown task 'kitchen'" in proc.stderr
    proc = _run(tmp_path, "cups", "pi06")
    assert proc.returncode == 2 and "unknown row 'pi06'" in proc.stderr
    proc = _run(tmp_path, "cups", "fm_vla")
    assert proc.returncode != 0 and "fm_vla needs FORCE_VAE" in proc.stderr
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
