"""The quickstart (`make run`): the paper's pipeline end to end on the buttons task, at CPU scale.

  1. generate buttons demonstrations (real MuJoCo, scripted expert)
  2. Stage 1: train the Force-VAE (CPU preset) and publish it
  3. Stage 2: train FM-VLA and the memoryless pi0.5 baseline side by side (sim preset, low-dim
     observations, one torch thread each), each then evaluated with the paper's protocol (6 trials
     per N in {1, 2, 3})
  4. the results table

Every step is the same command a user would type (printed before it runs), so the quickstart is also
the tutorial. Everything goes under outputs/quickstart/: data/, checkpoints/ (the published VAE),
vae_stage1/, table/<row>/ (training runs with their eval/ folders: metrics, trials, videos) and
table/table1.md.

  python -m fmvla.quickstart            # ~30 min on 2 cores
  python -m fmvla.quickstart --tiny     # seconds-scale smoke version (what the tests run)
"""

from __future__ import annotations

import argparse
import csv
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fmvla.paths import REPO_ROOT


@dataclass
class Budget:
    demos: int = 100
    vae_steps: int = 600
    policy_steps: int = 4000
    trials_per_target: int = 6
    workers: int = 2
    max_episode_s: float | None = None
    extra_stage1: tuple = ()
    extra_stage2: tuple = ()


TINY = Budget(demos=3, vae_steps=3, policy_steps=3, trials_per_target=1, max_episode_s=3.0,
              extra_stage1=("data.batch_size=2", "data.prepad_max=50", "model.net.width=32", "model.net.self_blocks=1",
                            "data.steps_per_epoch=3", "data.num_workers=0"),
              extra_stage2=("data.batch_size=2", "data.steps_per_epoch=3", "data.num_workers=0",
                            "data.val_items=4"))

ROWS = (("pi05", "pi0.5 (no memory)"), ("fm_vla", "FM-VLA (force memory)"))


@dataclass
class Step:
    title: str
    argv: list[str]


def _show(argv: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)


def run_step(step: Step, index: int, total: int) -> float:
    print(f"\n=== [{index}/{total}] {step.title}\n$ {_show(step.argv)}", flush=True)
    start = time.monotonic()
    subprocess.run(step.argv, cwd=REPO_ROOT, check=True)
    took = time.monotonic() - start
    print(f"=== [{index}/{total}] done in {took / 60:.1f} min", flush=True)
    return took


def _latest_step(run_dir: Path) -> int:
    """The last logged training step of a run (its CSV log), 0 before the first log line."""
    last = 0
    for path in run_dir.glob("csv/**/metrics.csv"):
        with open(path) as f:
            for row in csv.DictReader(f):
                if row.get("step"):
                    last = max(last, int(float(row["step"])))
    return last


def run_concurrently(steps: list[Step], run_dirs: list[Path], max_steps: int, index: int, total: int,
                     poll_s: float = 30.0) -> float:
    """Run independent jobs side by side (one torch thread each: the 2 cores do two sim policies at once),
    each job's output in <run_dir>.log, with one progress line for all of them."""
    print(f"\n=== [{index}/{total}] {' | '.join(s.title for s in steps)} (side by side)", flush=True)
    start = time.monotonic()
    procs = []
    for step, run_dir in zip(steps, run_dirs):
        log = run_dir.with_suffix(".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        print(f"$ {_show(step.argv)}\n  (output: {log})", flush=True)
        with open(log, "w") as f:
            procs.append(subprocess.Popen(step.argv, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT))
    try:
        while any(p.poll() is None for p in procs):
            time.sleep(poll_s)
            states = [f"{d.name}: {'done' if p.poll() is not None else f'step {_latest_step(d)}/{max_steps}'}"
                      for p, d in zip(procs, run_dirs)]
            print(f"  {(time.monotonic() - start) / 60:5.1f} min  " + " | ".join(states), flush=True)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
    failed = [d.with_suffix(".log") for p, d in zip(procs, run_dirs) if p.returncode != 0]
    if failed:
        raise subprocess.CalledProcessError(1, f"see {', '.join(map(str, failed))}")
    took = time.monotonic() - start
    print(f"=== [{index}/{total}] done in {took / 60:.1f} min", flush=True)
    return took


def stage2_steps(out: Path, ckpts: Path, data: Path, b: Budget) -> tuple[list[Step], list[Path]]:
    py = sys.executable
    trials = "{" + ",".join(f"{n}:{b.trials_per_target}" for n in (1, 2, 3)) + "}"
    workers = max(1, b.workers // len(ROWS))  # the jobs run side by side: share the cores
    steps, dirs = [], []
    for row, label in ROWS:
        run_dir = out / "table" / row
        argv = [py, "train.py", f"+experiment=paper/{row}", "task=buttons", "+preset=sim", "obs=lowdim",
                f"data.files=[{data}]", f"trainer.max_steps={b.policy_steps}", f"paths.checkpoint_dir={ckpts}",
                f"hydra.run.dir={run_dir}", "evaluation.enabled=true", f"evaluation.trials={trials}",
                f"evaluation.workers={workers}", *b.extra_stage2]
        if b.max_episode_s:
            argv.append(f"evaluation.max_episode_s={b.max_episode_s}")
        steps.append(Step(f"Stage 2: train + evaluate {label}", argv))
        dirs.append(run_dir)
    return steps, dirs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="seconds-scale budgets (a smoke test of every step)")
    ap.add_argument("--out", default="outputs/quickstart", help="where runs, evaluations and the table go")
    args = ap.parse_args(argv)
    b = TINY if args.tiny else Budget()
    out = Path(args.out)
    ckpts = out / "checkpoints"
    data = out / "data" / "buttons.hdf5"
    py = sys.executable
    total, start = 5, time.monotonic()
    run_step(Step("generate buttons demonstrations",
                  [py, "generate.py", "task=buttons", f"num_demos={b.demos}", f"out={data}", f"workers={b.workers}",
                   "progress=true"]), 1, total)
    run_step(Step("Stage 1: train the Force-VAE (CPU preset)",
                  [py, "train.py", "+experiment=vae_stage1_cpu", f"data.files=[{data}]", f"trainer.max_steps={b.vae_steps}",
                   f"paths.checkpoint_dir={ckpts}", f"hydra.run.dir={out}/vae_stage1", *b.extra_stage1]), 2, total)
    stage2, dirs = stage2_steps(out, ckpts, data, b)
    run_concurrently(stage2, dirs, b.policy_steps, 3, total, poll_s=2.0 if args.tiny else 30.0)
    run_step(Step("the results table", [py, "-m", "fmvla.eval.table", str(out / "table")]), 4, total)
    print(f"\n=== [5/5] quickstart finished in {(time.monotonic() - start) / 60:.1f} min")
    print(f"table: {out / 'table' / 'table1.md'}\nruns, plots, videos: {out}/  (wandb offline runs inside each)")
    print((out / "table" / "table1.md").read_text() if (out / "table" / "table1.md").is_file() else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
