"""The quickstart (`make run`) runs every one of its steps at tiny scale: data -> VAE -> two policies ->
evaluation -> table."""

from __future__ import annotations

import json

from fmvla.quickstart import main


def test_quickstart_runs_every_step_at_tiny_scale(tmp_path):
    out = tmp_path / "qs"
    assert main(["--tiny", "--out", str(out)]) == 0
    assert (out / "data" / "buttons.hdf5").is_file() and (out / "checkpoints" / "force_vae.ckpt").is_file()
    for row in ("pi05", "fm_vla"):
        metrics = json.loads((out / "table" / row / "eval" / "metrics.json").read_text())
        assert metrics["row"] == row and metrics["trials"] == 3 and set(metrics["by_target"]) == {"1", "2", "3"}
    table = (out / "table" / "table1.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("|")}
    fm = next(v for k, v in rows.items() if "FM-VLA (VAE, ours)" in k)
    pi = next(v for k, v in rows.items() if "0.5 (no history)" in k)
    assert "/3)" in fm and "/3)" in pi  # evaluated cells, e.g. "33.3 (1/3)", not "–"
