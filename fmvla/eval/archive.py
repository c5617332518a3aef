"""Keep a trained-and-evaluated run's result as a small folder that can be committed: a Table-1 cell.

    python -m fmvla.eval.archive RUN_DIR [RUN_DIR ...] --into experiments/cells/<task> [--eval NAME]

A run folder holds gigabytes of checkpoints and data references that do not outlive the machine; the result
of a cell is a few kilobytes. Each RUN_DIR is copied to <into>/<its name>/ as:

    .hydra/config.yaml, .hydra/overrides.yaml   what was trained (train.py's composed config and overrides)
    metrics.json                                the training's summary (global_step, validation metrics, ...)
    eval/metrics.json, eval/trials.jsonl        the evaluation (RUN_DIR/<NAME>/, default `eval`: the
                                                after-training one; an `eval.py out_dir=<run>/<name>` too)
    archived.json                               where it came from, when, and the training's steps and seconds

so `python -m fmvla.eval.table experiments/cells --out DIR` and `python -m fmvla.eval.outcomes` read the
archived cells exactly as they read the run folders. Nothing is overwritten: an existing cell is an error; a
cell is staged under a hidden name and renamed when complete.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shutil
import sys
from pathlib import Path

from fmvla.eval.runner import METRICS_FILE, TRIALS_FILE

CONFIG_FILES = (".hydra/config.yaml", ".hydra/overrides.yaml")
TRAINING_SUMMARY = "metrics.json"  # fmvla.training.run_training's summary, at the run's top level


class ArchiveError(ValueError):
    """A run folder that cannot be archived as a cell (what is missing is named)."""


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ArchiveError(f"{path}: not readable as JSON ({e})") from e
    if not isinstance(data, dict):
        raise ArchiveError(f"{path}: expected a JSON object")
    return data


def cell_path(run_dir: Path, into: Path) -> Path:
    return Path(into) / Path(run_dir).resolve().name


def archive_run(run_dir: Path, into: Path, eval_name: str = "eval") -> Path:
    """Copy `run_dir`'s result files into `into/<run_dir's name>/`; returns that folder."""
    run_dir = Path(run_dir)
    eval_dir = run_dir / eval_name
    missing = [str(p) for p in (eval_dir / METRICS_FILE, eval_dir / TRIALS_FILE) if not p.is_file()]
    if missing:
        raise ArchiveError(f"{run_dir}: not an evaluated run folder, missing {', '.join(missing)}")
    metrics = _read_json(eval_dir / METRICS_FILE)
    try:
        successes, trials = int(metrics["successes"]), int(metrics["trials"])
    except (KeyError, TypeError, ValueError) as e:
        raise ArchiveError(f"{eval_dir / METRICS_FILE}: expected integer 'trials' and 'successes' ({e!r})") from e
    dest = cell_path(run_dir, into)
    if dest.exists():
        raise ArchiveError(f"{dest} exists: a cell is archived once (remove it to replace it)")

    training = _read_json(run_dir / TRAINING_SUMMARY) if (run_dir / TRAINING_SUMMARY).is_file() else {}
    # staged under a hidden name: fmvla.eval.table skips hidden folders, so a crash leaves no half cell it reads
    staging = dest.with_name(f".{dest.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for rel in CONFIG_FILES:
        if (run_dir / rel).is_file():
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(run_dir / rel, staging / rel)
    if training:
        shutil.copy2(run_dir / TRAINING_SUMMARY, staging / TRAINING_SUMMARY)
    (staging / "eval").mkdir(parents=True, exist_ok=True)
    for name in (METRICS_FILE, TRIALS_FILE):
        shutil.copy2(eval_dir / name, staging / "eval" / name)
    provenance = {
        "source": str(run_dir.resolve()), "evaluation": eval_name,
        "archived_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "task": metrics.get("task"), "row": metrics.get("row"),
        "successes": successes, "trials": trials,
        "global_step": training.get("global_step"), "train_seconds": training.get("train_seconds"),
    }
    (staging / "archived.json").write_text(json.dumps(provenance, indent=2) + "\n")
    staging.rename(dest)  # a crash leaves a .partial folder, never a half cell under the real name
    return dest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmvla.eval.archive", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--into", type=Path, required=True, help="the cells folder, e.g. experiments/cells/cups")
    p.add_argument("--eval", dest="eval_name", default="eval",
                   help="the evaluation folder inside each run (default: eval, the after-training one)")
    args = p.parse_args(argv)
    names = [cell_path(d, args.into).name for d in args.run_dirs]
    clashes = sorted({n for n in names if names.count(n) > 1})
    if clashes:  # e.g. the job folders 0, 1, ... of two multiruns: archive them into different folders
        print(f"error: several run folders share the cell name(s) {clashes}", file=sys.stderr)
        return 2
    try:
        for run_dir in args.run_dirs:
            dest = archive_run(run_dir, args.into, args.eval_name)
            prov = _read_json(dest / "archived.json")
            print(f"{dest}: {prov['row']} on {prov['task']}, {prov['successes']}/{prov['trials']}")
    except (ArchiveError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
