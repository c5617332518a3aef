"""How far each trial got, compared across arms of training runs: the counts the wipe and cups sections of
experiments/README.md report (never grasped, a stroke, a round, the count reached), with Fisher p values.

An arm is one or more evaluations of checkpoints, e.g. two training seeds of one recipe: its counts are
pooled over them. An evaluation is a folder (`trials.jsonl`, and `metrics.json` for the task) or several
folders of one checkpoint joined by `+` (e.g. its first 18 seeds and, from another eval.py run with
`seed_start=`, the next 18). Only the seeds present in every evaluation are counted, so arms are compared
on the same trials even when an evaluation was stopped early.

  python -m fmvla.eval.outcomes quat=RUN_A/eval,RUN_B/eval18+RUN_B/eval18b nosw=RUN_C/eval [--task wipe]

Each outcome of a trial is a yes/no: `success`; `<event> >= 1` for each event the env counts; `count = N`
(buttons, wipe: the task's memory event reached the target, whatever happened after); and each failure detail the env
wrote (e.g. "sponge never grasped"). The p value beside an arm's count is Fisher's one-sided test against
the first arm, in the direction the counts differ.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from fmvla.eval.runner import METRICS_FILE, TRIALS_FILE
from fmvla.eval.stats import fisher_one_sided
from fmvla.tasks.registry import MEMORY_EVENT, TARGET_IS_EVENT_COUNT


@dataclass(frozen=True)
class Evaluation:
    folder: Path
    task: str
    trials: dict[int, dict]  # evaluation seed -> its trial record


def load_evaluation(folder: str | Path, task: str | None = None) -> Evaluation:
    """One evaluation folder's trials by seed. The task comes from its metrics.json unless given (a stopped
    evaluation has only trials.jsonl)."""
    folder = Path(folder)
    path = folder / TRIALS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {TRIALS_FILE} (not an evaluation folder of eval.py?)")
    trials: dict[int, dict] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            seed = int(record["seed"])
            record["target"], record["success"] = int(record["target"]), bool(record["success"])
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}:{n}: not a trial record ({err})") from None
        if seed in trials:
            raise ValueError(f"{path}:{n}: seed {seed} appears twice")
        trials[seed] = record
    if task is None:
        metrics = folder / METRICS_FILE
        if not metrics.is_file():
            raise FileNotFoundError(f"{metrics}: missing, so the task is unknown; pass --task")
        task = json.loads(metrics.read_text()).get("task")
    if task not in MEMORY_EVENT:
        raise ValueError(f"{folder}: task {task!r} is not one of {sorted(MEMORY_EVENT)}")
    return Evaluation(folder, task, trials)


def trial_outcomes(record: dict, task: str) -> dict[str, bool]:
    """The yes/no outcomes of one trial record (see the module docstring)."""
    events = record.get("events") or {}
    out = {"success": bool(record["success"])}
    for name, count in sorted(events.items()):
        out[f"{name} >= 1"] = int(count) >= 1
    if task in TARGET_IS_EVENT_COUNT:
        out["count = N"] = int(events.get(MEMORY_EVENT[task], 0)) == int(record["target"])
    if not record["success"] and record.get("detail"):
        out[str(record["detail"])] = True
    return out


def join_evaluations(parts: list[Evaluation]) -> Evaluation:
    """Several folders of one checkpoint's evaluation (disjoint seeds) as one."""
    trials: dict[int, dict] = {}
    for part in parts:
        if part.task != parts[0].task:
            raise ValueError(f"{part.folder}: task {part.task!r}, but {parts[0].folder} is {parts[0].task!r}")
        twice = sorted(set(trials) & set(part.trials))
        if twice:
            raise ValueError(f"{part.folder}: seeds {twice[:3]}... are also in an earlier folder of this evaluation")
        trials.update(part.trials)
    return Evaluation(parts[0].folder, parts[0].task, trials)


@dataclass(frozen=True)
class Arm:
    label: str
    trials: int
    counts: Counter  # outcome -> trials with it


def compare(arms: dict[str, list[Evaluation]], common_seeds: bool = True) -> tuple[list[Arm], list[int]]:
    """Each arm's outcome counts, pooled over its evaluations, on the seeds every evaluation has (or, with
    common_seeds=False, on all of each evaluation's own)."""
    evaluations = [e for evals in arms.values() for e in evals]
    if not evaluations:
        raise ValueError("compare: no evaluations given")
    tasks = {e.task for e in evaluations}
    if len(tasks) > 1:
        raise ValueError(f"compare: evaluations of different tasks {sorted(tasks)}")
    task = tasks.pop()
    seeds = sorted(set.intersection(*(set(e.trials) for e in evaluations)))
    if common_seeds and not seeds:
        raise ValueError("compare: the evaluations share no seed; pass common_seeds=False (--all-seeds)")
    result = []
    for label, evals in arms.items():
        counts: Counter = Counter()
        trials = 0
        for e in evals:
            for seed in (seeds if common_seeds else sorted(e.trials)):
                counts.update({k: int(v) for k, v in trial_outcomes(e.trials[seed], task).items()})  # zeros keep a column
                trials += 1
        result.append(Arm(label, trials, counts))
    return result, seeds


def format_table(arms: list[Arm]) -> str:
    """A markdown table: an arm per row (with its trial count), an outcome per column, each cell the number of
    trials with it and, after the first arm, Fisher's one-sided p against the first arm."""
    seen = {k for a in arms for k in a.counts}
    names = ["success"] + sorted(seen - {"success", "count = N"}) + ["count = N"] * ("count = N" in seen)
    lines = ["| arm | trials | " + " | ".join(names) + " |", "| --- " * (len(names) + 2) + "|"]
    base = arms[0]
    for arm in arms:
        cells = []
        for name in names:
            k, cell = arm.counts[name], str(arm.counts[name])
            if arm is not base:
                b = base.counts[name]
                higher = k / arm.trials >= b / base.trials
                p = (fisher_one_sided(k, arm.trials, b, base.trials) if higher
                     else fisher_one_sided(b, base.trials, k, arm.trials))
                cell += f" ({'>' if higher else '<'} p={p:.2g})"
            cells.append(cell)
        lines.append(f"| {arm.label} | {arm.trials} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse_arm(spec: str) -> tuple[str, list[list[str]]]:
    """'label=A,B+C' -> ('label', [['A'], ['B', 'C']]): evaluations split by ',', their folders by '+'."""
    label, sep, folders = spec.partition("=")
    if not sep or not label or not folders:
        raise ValueError(f"arm {spec!r}: expected label=FOLDER[+FOLDER][,FOLDER...]")
    return label, [[f for f in e.split("+") if f] for e in folders.split(",") if e]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fmvla.eval.outcomes", description=__doc__.split("\n\n")[0])
    parser.add_argument("arms", nargs="+", help="label=FOLDER[+FOLDER][,FOLDER...]: the first is the baseline")
    parser.add_argument("--task", default=None, help="for folders without metrics.json")
    parser.add_argument("--all-seeds", action="store_true", help="count every trial, not only the shared seeds")
    args = parser.parse_args(argv)
    try:
        arms = {}
        for spec in args.arms:
            label, folders = parse_arm(spec)
            if label in arms:
                raise ValueError(f"arm {label!r} given twice")
            arms[label] = [join_evaluations([load_evaluation(f, args.task) for f in parts]) for parts in folders]
        result, seeds = compare(arms, common_seeds=not args.all_seeds)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not args.all_seeds:
        print(f"{len(seeds)} shared seeds ({seeds[0]}-{seeds[-1]})")
    print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
