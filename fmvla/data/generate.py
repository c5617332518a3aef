"""Generate a task's demonstration dataset with its scripted expert: parallel, resumable, atomic.

Seeds are tried in increasing order from `seed_start`; only successful episodes are kept. Each
finished episode is written at once to its own part file (failures to a small JSON record), so a
killed run loses at most the episodes in flight and a rerun continues where it stopped. When enough
episodes succeeded, the smallest `num_demos` successful seeds are merged into the final file: the
dataset is the same whatever the number of workers. Workers are spawned, never forked (robosuite's
OpenGL state must not cross a fork), and each builds its env once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import sys
import time
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from fmvla.data import store
from fmvla.utils import exit_on_interrupt, exit_with_parent

_WORKER: dict = {}


@dataclass
class GenerationReport:
    out: str
    task: str
    num_demos: int
    attempted: int = 0
    succeeded: int = 0
    failed: int = 0
    failure_reasons: dict = field(default_factory=dict)
    resumed_parts: int = 0
    wall_s: float = 0.0
    demos_per_min: float = 0.0
    already_complete: bool = False

    @property
    def success_rate(self) -> float:
        return self.succeeded / self.attempted if self.attempted else 0.0

    def lines(self) -> list[str]:
        if self.already_complete:
            return [f"{self.out}: already holds {self.num_demos} demos (overwrite=true to regenerate)"]
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(self.failure_reasons.items())) or "none"
        return [
            f"wrote {self.out}: {self.num_demos} demos of task '{self.task}'",
            f"expert: {self.succeeded}/{self.attempted} episodes succeeded ({100 * self.success_rate:.1f}%), "
            f"{self.failed} failed ({reasons}); {self.resumed_parts} episodes reused from an earlier run",
            f"time: {self.wall_s:.0f} s ({self.demos_per_min:.1f} demos/min)",
        ]


def parts_dir_for(out: Path) -> Path:
    return out.parent / f".{out.name}.parts"


def _init_worker(task: str, env_kwargs: dict, expert_config: dict | None, parts_dir: str) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    exit_with_parent()
    exit_on_interrupt()
    from fmvla.tasks.registry import make_env

    _WORKER.update(task=task, env_kwargs=env_kwargs, expert_config=expert_config, parts_dir=parts_dir,
                   env=make_env(task, **env_kwargs))


def _run_seed(seed: int) -> tuple[int, bool, str | None, int]:
    """Worker: one expert episode, written to its part (or failure record) before returning."""
    from fmvla.tasks.rollout import record_expert_episode

    w = _WORKER
    ep = record_expert_episode(w["env"], task=w["task"], seed=seed, env_kwargs=w["env_kwargs"],
                               expert_config=w["expert_config"])
    if ep.success:
        store.write_part(w["parts_dir"], ep)
    else:
        store.record_failure(w["parts_dir"], seed, ep.failure_reason or "failed",
                             {"events": ep.info.get("final_events", {}), "target": ep.target})
    return seed, ep.success, ep.failure_reason, ep.num_steps


def generate_dataset(
    *,
    task: str,
    out,
    num_demos: int,
    env_kwargs: dict,
    expert_config: dict | None = None,
    workers: int = 1,
    seed_start: int = 0,
    valid_fraction: float = 0.1,
    overwrite: bool = False,
    max_failure_rate: float = 0.5,
    progress: bool = True,
    extra_attrs: dict | None = None,
) -> GenerationReport:
    out = Path(out)
    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    report = GenerationReport(out=str(out), task=task, num_demos=num_demos)
    parts_dir = parts_dir_for(out)
    if out.exists() and not overwrite and not parts_dir.exists():
        summary = store.validate_dataset(out)
        if summary["task"] == task and summary["num_demos"] >= num_demos:
            report.already_complete = True
            return report
        raise FileExistsError(
            f"{out}: exists with {summary['num_demos']} demos of task '{summary['task']}'; pass overwrite=true "
            f"to regenerate it, or out=<another path>"
        )
    if overwrite and parts_dir.exists():
        shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)

    done, failed = store.scan_parts(parts_dir)
    report.resumed_parts = len(done) + len(failed)
    successes = set(done)
    reasons = Counter(rec.get("reason", "failed") for rec in failed.values())
    report.attempted, report.failed = len(done) + len(failed), len(failed)
    skip = set(done) | set(failed)
    start = time.monotonic()

    def seeds():
        seed = seed_start
        while True:
            if seed not in skip:
                yield seed
            seed += 1

    bar = tqdm(total=num_demos, initial=min(len(successes), num_demos), desc=f"generate {task}", unit="demo",
               disable=not progress, dynamic_ncols=True)
    ctx = mp.get_context("spawn")
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(task, env_kwargs, expert_config, str(parts_dir)))
    try:
        seed_iter = seeds()
        in_flight = set()
        while len(successes) < num_demos or in_flight:
            while len(successes) + len(in_flight) < num_demos and len(in_flight) < 2 * workers:
                in_flight.add(pool.submit(_run_seed, next(seed_iter)))
            finished, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
            for fut in finished:
                seed, ok, reason, _ = fut.result()
                report.attempted += 1
                if ok:
                    successes.add(seed)
                    bar.update(1 if len(successes) <= num_demos else 0)
                else:
                    report.failed += 1
                    reasons[reason or "failed"] += 1
                bar.set_postfix(failed=report.failed)
            if report.attempted >= 20 and report.failed > max_failure_rate * report.attempted:
                raise RuntimeError(
                    f"{task}: the expert failed {report.failed} of {report.attempted} episodes ({dict(reasons)}); "
                    f"finished episodes are kept in {parts_dir}"
                )
    except BaseException:  # Ctrl-C or an error: drop the queued episodes instead of running them all first
        pool.shutdown(wait=False, cancel_futures=True)
        print(f"generate {task}: stopped; {len(successes)} finished episodes are kept in {parts_dir} (the "
              "same command continues from them)", file=sys.stderr)
        raise
    pool.shutdown()
    bar.close()

    chosen = sorted(successes)[:num_demos]
    parts, _ = store.scan_parts(parts_dir)
    root_attrs = {
        "task": task,
        "control_freq": float(env_kwargs.get("control_freq", 20.0)),
        "wrench_freq": float(env_kwargs.get("wrench_freq", 100.0)),
        "env_kwargs": env_kwargs,
        "expert_config": expert_config or {},
        "seeds": [int(s) for s in chosen],
        "generation": {"attempted": report.attempted, "failed": report.failed, "failure_reasons": dict(reasons)},
        **(extra_attrs or {}),
    }
    store.merge_parts(out, [parts[s] for s in chosen], root_attrs=root_attrs, valid_fraction=valid_fraction)
    shutil.rmtree(parts_dir)  # the merged file is complete and renamed into place: parts are redundant now
    report.succeeded = report.attempted - report.failed
    report.failure_reasons = dict(reasons)
    report.wall_s = time.monotonic() - start
    new_demos = max(report.succeeded - len(done), 0)
    report.demos_per_min = 60.0 * new_demos / report.wall_s if report.wall_s > 0 else 0.0
    return report
