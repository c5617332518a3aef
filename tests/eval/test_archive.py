"""A trained and evaluated Stage-2 run kept as a committable cell: the files, the provenance, the tables from it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fmvla.config import compose_train_config
from fmvla.eval import table
from fmvla.eval.archive import ArchiveError, archive_run
from fmvla.eval.outcomes import compare, load_evaluation

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def evaluated_run(tiny_dataset, tmp_path_factory):
    from fmvla.training import run_training

    run = tmp_path_factory.mktemp("runs") / "pi05_buttons_seed0"
    cfg = compose_train_config(["+experiment=paper/pi05", "task=buttons", "obs=lowdim", "+preset=sim", "logger=csv",
                                "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2", "data.val_items=4",
                                "trainer.max_steps=2", "trainer.max_time=00:00:10:00", "data.steps_per_epoch=2",
                                f"data.files=[{tiny_dataset[0]}]", "evaluation.trials={1: 1, 2: 1}",
                                "evaluation.videos=0", "evaluation.workers=1", "evaluation.max_episode_s=2"], run)
    result = run_training(cfg)
    (run / ".hydra").mkdir()  # what train.py's Hydra writes beside the run
    (run / ".hydra" / "config.yaml").write_text("row: pi05\ntask:\n  name: buttons\n")
    return run, result


def test_a_run_is_archived_as_a_cell_the_tables_read(evaluated_run, tmp_path):
    run, result = evaluated_run
    assert result["global_step"] == 2 and 0 < result["train_seconds"] < 600  # the Timer's clock, for the cell's wall

    cell = archive_run(run, tmp_path / "cells" / "buttons")
    assert cell == tmp_path / "cells" / "buttons" / run.name
    files = sorted(str(p.relative_to(cell)) for p in cell.rglob("*") if p.is_file())
    assert files == [".hydra/config.yaml", "archived.json", "eval/metrics.json", "eval/trials.jsonl", "metrics.json"]
    assert sum(p.stat().st_size for p in cell.rglob("*") if p.is_file()) < 100_000  # no checkpoint came along
    prov = json.loads((cell / "archived.json").read_text())
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    assert (prov["row"], prov["task"], prov["trials"], prov["global_step"]) == ("pi05", "buttons", 2, 2)
    assert prov["successes"] == metrics["successes"] and prov["train_seconds"] == result["train_seconds"]
    assert prov["source"] == str(run.resolve())

    # the archived cell reads as the run did: the trial records and Table 1
    (arm,), seeds = compare({"pi05": [load_evaluation(cell / "eval")]})
    assert arm.trials == 2 and seeds == [1_000_000, 1_000_001]
    report = table.write_tables(tmp_path / "cells", tmp_path / "tables")
    assert report["jobs"] == 1
    rate = 100 * metrics["successes"] / 2
    assert f"| π0.5 (no history) | – | {rate:.1f} ({metrics['successes']}/2) |" in report["markdown"]
    minutes = f"{result['train_seconds'] / 60:.1f}"
    assert f"| π0.5 (no history) | – | – | 2 | {minutes} | – | – |" in (tmp_path / "tables" / "table1_budget.md").read_text()

    with pytest.raises(ArchiveError, match="exists: a cell is archived once"):
        archive_run(run, tmp_path / "cells" / "buttons")
    # a cell left half-staged by a crash is hidden from the tables
    staged = tmp_path / "cells" / "buttons" / ".other.partial" / "eval"
    staged.mkdir(parents=True)
    (staged / "metrics.json").write_text((cell / "eval" / "metrics.json").read_text())
    assert table.write_tables(tmp_path / "cells", tmp_path / "tables")["jobs"] == 1


def test_a_run_without_hydra_files_is_archived_with_what_it_has(evaluated_run, tmp_path):
    run, _ = evaluated_run
    bare = tmp_path / "bare_run"
    (bare / "eval").mkdir(parents=True)
    for name in ("metrics.json",):
        (bare / name).write_text((run / name).read_text())
    for name in ("metrics.json", "trials.jsonl"):
        (bare / "eval" / name).write_text((run / "eval" / name).read_text())
    cell = archive_run(bare, tmp_path / "cells")
    assert sorted(str(p.relative_to(cell)) for p in cell.rglob("*") if p.is_file()) == [
        "archived.json", "eval/metrics.json", "eval/trials.jsonl", "metrics.json"]


def test_what_is_not_an_evaluated_run_is_named(evaluated_run, tmp_path):
    run, _ = evaluated_run
    with pytest.raises(ArchiveError, match=r"missing .*eval36/metrics.json"):
        archive_run(run, tmp_path, eval_name="eval36")
    broken = tmp_path / "broken"
    (broken / "eval").mkdir(parents=True)
    (broken / "eval" / "metrics.json").write_text("{not json")
    (broken / "eval" / "trials.jsonl").write_text("")
    with pytest.raises(ArchiveError, match=r"broken/eval/metrics.json: not readable as JSON"):
        archive_run(broken, tmp_path / "cells")
    assert not (tmp_path / "cells").exists()
    proc = subprocess.run([sys.executable, "-m", "fmvla.eval.archive", str(broken), "--into", str(tmp_path / "c")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "error: " in proc.stderr and "metrics.json" in proc.stderr
    (broken / "eval" / "metrics.json").write_text('{"trials": 2, "successes": "two"}')
    with pytest.raises(ArchiveError, match="expected integer 'trials' and 'successes'"):
        archive_run(broken, tmp_path / "cells")
    proc = subprocess.run([sys.executable, "-m", "fmvla.eval.archive", str(run), str(broken), "--into",
                           str(tmp_path / "c"), "--eval", "eval"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "error: " in proc.stderr
