"""The quickstart (`make run`): the paper's pipeline end to end on the buttons task, at CPU scale.

  1. generate buttons demonstrations (real MuJoCo, scripted expert)
  2. Stage 1: train the Force-VAE (CPU preset) and publish it
  3. Stage 2: train FM-VLA and the memoryless pi0.5 baseline side by side (sim preset, low-dim
     observations, one torch thread each), each then evaluated with the paper's protocol
  4. the report: both rows on buttons with 95% intervals and Fisher's p (quickstart.md), a figure
     (quickstart.png), a JSON summary with the wall time per stage (quickstart.json), and Table 1

Every stage is the command a user would type (printed before it runs); its output goes to
<out>/logs/<stage>.log, and a progress line with the expected remaining time is printed while it runs.
A failing stage stops the quickstart with its name and log file. Re-running continues: finished stages
are skipped (the demonstrations, the published VAE, each row's evaluation) and an interrupted training
resumes from its last checkpoint.

  python -m fmvla.quickstart            # make run
  python -m fmvla.quickstart --quick    # make run QUICK=1: a shorter run that shows the pipeline turn
  python -m fmvla.quickstart --tiny     # seconds-scale smoke version (what the tests run)
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fmvla.paths import REPO_ROOT


@dataclass(frozen=True)
class Budget:
    name: str
    demos: int
    vae_steps: int
    policy_steps: int
    trials_per_target: int
    workers: int = 2
    max_episode_s: float | None = None
    # expected wall seconds per stage on 2 cores (experiments/README.md, "Quickstart end to end"): the
    # progress line's estimate until the stage's own progress gives a better one
    expected_s: tuple = (630.0, 210.0, 2700.0, 30.0)
    extra_stage1: tuple = ()
    extra_stage2: tuple = ()


FULL = Budget("full", demos=100, vae_steps=600, policy_steps=4000, trials_per_target=12)
QUICK = Budget("quick", demos=100, vae_steps=600, policy_steps=4000, trials_per_target=6,
               expected_s=(630.0, 210.0, 2100.0, 30.0))
TINY = Budget("tiny", demos=3, vae_steps=3, policy_steps=3, trials_per_target=1, max_episode_s=3.0,
              expected_s=(20.0, 20.0, 60.0, 5.0),
              extra_stage1=("data.batch_size=2", "data.prepad_max=50", "model.net.width=32", "model.net.self_blocks=1",
                            "data.steps_per_epoch=3", "data.num_workers=0"),
              extra_stage2=("data.batch_size=2", "data.steps_per_epoch=3", "data.num_workers=0",
                            "data.val_items=4"))

ROWS = {"pi05": "pi0.5 (no memory)", "fm_vla": "FM-VLA (force memory)"}


class StageFailed(RuntimeError):
    pass


@dataclass
class Job:
    argv: list[str]
    log: Path
    progress: Callable[[], float]  # 0..1 from the job's own files


@dataclass
class Stage:
    key: str
    title: str
    expected_s: float
    done: Callable[[], bool]
    jobs: Callable[[], list[Job]]


def _show(argv: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)


def latest_step(run_dir: Path) -> int:
    """The last logged training step of a run (its CSV logs), 0 before the first log line."""
    last = 0
    for path in run_dir.glob("csv/**/metrics.csv"):
        with open(path) as f:
            for row in csv.DictReader(f):
                if row.get("step"):
                    last = max(last, int(float(row["step"])))
    return last


def _lines(path: Path) -> int:
    if not path.is_file():
        return 0
    with open(path) as f:
        return sum(1 for _ in f)


def _remaining(elapsed: float, fraction: float, start_fraction: float, expected: float) -> float:
    """Seconds left: at the pace of this start (a resumed stage began at start_fraction), once there is
    some of it; before that, what is left of the expected time."""
    done_now = fraction - start_fraction
    if done_now >= 0.05 * (1 - start_fraction):
        return elapsed * (1 - fraction) / done_now
    return max(expected * (1 - start_fraction) - elapsed, 0.0)


def run_stage(stage: Stage, index: int, total: int, poll_s: float) -> dict:
    """Run a stage's jobs side by side, a progress line every poll_s; -> {"wall_s", "skipped"}."""
    head = f"[{index}/{total}] {stage.title}"
    if stage.done():
        print(f"\n=== {head}: done before, skipped", flush=True)
        return {"wall_s": 0.0, "skipped": True}
    print(f"\n=== {head} (expected ~{stage.expected_s / 60:.0f} min)", flush=True)
    jobs, procs, start = stage.jobs(), [], time.monotonic()
    start_fraction = min(j.progress() for j in jobs)
    for job in jobs:
        job.log.parent.mkdir(parents=True, exist_ok=True)
        print(f"$ {_show(job.argv)}\n  (output: {job.log})", flush=True)
        with open(job.log, "a") as f:
            procs.append(subprocess.Popen(job.argv, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT))
    try:
        # until all are done, or one failed (the others are stopped: a re-run resumes them)
        while any(p.poll() is None for p in procs) and not any(p.poll() for p in procs):
            time.sleep(poll_s)
            elapsed = time.monotonic() - start
            fraction = min(j.progress() for j in jobs)
            print(f"  {head}: {elapsed / 60:5.1f} min, {100 * fraction:3.0f}%, "
                  f"~{_remaining(elapsed, fraction, start_fraction, stage.expected_s) / 60:.0f} min left", flush=True)
    finally:
        stopped = [p.poll() is None for p in procs]
        for p, stop in zip(procs, stopped):
            if stop:
                p.terminate()
        for p in procs:
            p.wait()
    failed = [(j, p.returncode) for j, p, stop in zip(jobs, procs, stopped) if p.returncode != 0 and not stop]
    if failed:
        job, code = failed[0]
        tail = job.log.read_text(errors="replace").splitlines()[-15:] if job.log.is_file() else []
        raise StageFailed(f"stage {index}/{total} '{stage.title}' failed (exit {code}); its log: {job.log}\n"
                          + "\n".join(f"  | {line}" for line in tail))
    took = time.monotonic() - start
    print(f"=== {head}: done in {took / 60:.1f} min", flush=True)
    return {"wall_s": round(took, 1), "skipped": False}


def stages(out: Path, b: Budget) -> list[Stage]:
    py = sys.executable
    data, ckpts, logs = out / "data" / "buttons.hdf5", out / "checkpoints", out / "logs"
    vae_dir, vae_ckpt = out / "vae_stage1", out / "checkpoints" / "force_vae.ckpt"
    parts = data.parent / f".{data.name}.parts"

    def resume(run_dir: Path) -> list[str]:
        last = run_dir / "checkpoints" / "last.ckpt"
        return [f"ckpt_path={last}"] if last.is_file() else []

    def data_jobs():
        argv = [py, "generate.py", "task=buttons", f"num_demos={b.demos}", f"out={data}", f"workers={b.workers}",
                "progress=false"]
        return [Job(argv, logs / "1_demonstrations.log", lambda: len(list(parts.glob("seed_*.hdf5"))) / b.demos)]

    def vae_jobs():
        argv = [py, "train.py", "+experiment=vae_stage1_cpu", f"data.files=[{data}]",
                f"trainer.max_steps={b.vae_steps}", f"paths.checkpoint_dir={ckpts}", f"hydra.run.dir={vae_dir}",
                *b.extra_stage1, *resume(vae_dir)]
        return [Job(argv, logs / "2_force_vae.log", lambda: latest_step(vae_dir) / b.vae_steps)]

    trials = "{" + ",".join(f"{n}:{b.trials_per_target}" for n in (1, 2, 3)) + "}"
    eval_trials = 3 * b.trials_per_target

    def row_dir(row: str) -> Path:
        return out / "table" / row

    def row_done(row: str) -> bool:
        return (row_dir(row) / "eval" / "metrics.json").is_file()

    def policy_jobs():
        jobs = []
        workers = max(1, b.workers // len(ROWS))  # the two jobs run side by side: they share the cores
        for row in ROWS:
            if row_done(row):
                continue
            d = row_dir(row)
            argv = [py, "train.py", f"+experiment=paper/{row}", "task=buttons", "+preset=sim", "obs=lowdim",
                    f"data.files=[{data}]", f"trainer.max_steps={b.policy_steps}", f"paths.checkpoint_dir={ckpts}",
                    f"hydra.run.dir={d}", "evaluation.enabled=true", f"evaluation.trials={trials}",
                    f"evaluation.workers={workers}", *b.extra_stage2, *resume(d)]
            if b.max_episode_s:
                argv.append(f"evaluation.max_episode_s={b.max_episode_s}")
            jobs.append(Job(argv, logs / f"3_{row}.log",
                            lambda d=d: 0.8 * min(latest_step(d) / b.policy_steps, 1.0)
                            + 0.2 * _lines(d / "eval" / "trials.jsonl") / eval_trials))
        return jobs

    def report_jobs():
        return [Job([py, "-m", "fmvla.eval.table", str(out / "table")], logs / "4_tables.log", lambda: 0.0)]

    e = b.expected_s
    return [
        Stage("demonstrations", f"generate {b.demos} buttons demonstrations", e[0], data.is_file, data_jobs),
        Stage("force_vae", f"Stage 1: train the Force-VAE ({b.vae_steps} steps, CPU preset)", e[1], vae_ckpt.is_file,
              vae_jobs),
        Stage("policies", f"Stage 2: train + evaluate {' and '.join(ROWS.values())} ({b.policy_steps} steps, "
              f"{eval_trials} trials each)", e[2], lambda: all(row_done(r) for r in ROWS), policy_jobs),
        Stage("tables", "Table 1 from the evaluations", e[3], lambda: False, report_jobs),
    ]


def check_budget(out: Path, b: Budget) -> None:
    """A folder holds one budget's stages (a re-run continues them): refuse to mix another budget's in."""
    path = out / "budget.json"
    mine = dataclasses.asdict(b)
    if path.is_file():
        held = json.loads(path.read_text())
        if held != json.loads(json.dumps(mine)):
            raise StageFailed(f"{out} holds a quickstart run of budget '{held.get('name')}', not '{b.name}': its "
                              f"finished stages would be reused; pass --out <another folder> or delete {out}")
        return
    out.mkdir(parents=True, exist_ok=True)
    from fmvla.utils import write_json_atomic

    write_json_atomic(path, mine, indent=2)


def last_screen(out: Path, s: dict) -> str:
    from fmvla.eval.quickstart_report import markdown

    runs = sorted(str(p) for p in (out / "table").glob("*/wandb/offline-run-*"))
    videos = sorted(str(p) for p in (out / "table").glob("*/eval/videos"))
    per_stage = ", ".join(f"{k} {v['wall_s'] / 60:.1f}" for k, v in s["stages"].items())
    lines = ["", markdown(s, ROWS),
             f"quickstart finished in {s['wall_s'] / 60:.1f} min of stages run now ({per_stage} min)",
             f"  table:   {out / 'quickstart.md'}  (Table 1 of the runs: {out / 'table' / 'table1.md'})",
             f"  figure:  {out / 'quickstart.png'}",
             f"  summary: {out / 'quickstart.json'}",
             f"  videos:  {', '.join(videos) or '(none)'}",
             f"  wandb (offline): {', '.join(runs) or '(none)'}"]
    if runs:
        lines.append(f"  to upload: wandb sync {' '.join(runs)}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="fewer evaluation trials: see the pipeline turn")
    size.add_argument("--tiny", action="store_true", help="seconds-scale budgets (a smoke test of every stage)")
    ap.add_argument("--out", default=None, help="where runs, evaluations and the report go (default: "
                    "outputs/quickstart, or outputs/quickstart_<quick|tiny>)")
    ap.add_argument("--record", action="store_true",
                    help="also write the summary to experiments/tables/quickstart.json (the measured run)")
    args = ap.parse_args(argv)
    b = TINY if args.tiny else QUICK if args.quick else FULL
    out = Path(args.out or ("outputs/quickstart" if b is FULL else f"outputs/quickstart_{b.name}"))
    try:
        check_budget(out, b)
    except StageFailed as e:
        print(f"quickstart: {e}", file=sys.stderr)
        return 2
    plan = stages(out, b)
    print(f"quickstart ({b.name}): {len(plan)} stages, expected ~{sum(b.expected_s) / 60:.0f} min on 2 cores; "
          f"output under {out}/", flush=True)
    results = {}
    try:
        for i, stage in enumerate(plan, 1):
            results[stage.key] = run_stage(stage, i, len(plan), poll_s=2.0 if args.tiny else 30.0)
    except StageFailed as e:
        print(f"\nquickstart stopped: {e}\nfix the cause and re-run: finished stages are kept", file=sys.stderr)
        return 1
    from fmvla.eval.quickstart_report import write_report

    summary = write_report({row: out / "table" / row for row in ROWS}, ROWS, out, results,
                           budget=dataclasses.asdict(b))
    if args.record:
        from fmvla.utils import write_json_atomic

        write_json_atomic(REPO_ROOT / "experiments" / "tables" / "quickstart.json", summary, indent=2)
    print(last_screen(out, summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
