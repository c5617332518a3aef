"""The quickstart (`make run`): the paper's pipeline end to end on the buttons task, at CPU scale.

  1. generate buttons demonstrations (real MuJoCo, scripted expert)
  2. Stage 1: train the Force-VAE (CPU preset) and publish it
  3. Stage 2: train FM-VLA and the memoryless pi0.5 baseline (sim preset, low-dim observations)
  4. evaluate both with the paper's protocol (6 trials per N in {1, 2, 3}) and print the table

Every step is the same command a user would type (printed before it runs), so the quickstart is also
the tutorial. Everything goes under outputs/quickstart/: data/, checkpoints/ (the published VAE),
vae_stage1/, table/<row>/ (training runs with their eval/ folders: metrics, trials, videos) and
table/table1.md.

  python -m fmvla.quickstart            # ~30 min on 2 cores
  python -m fmvla.quickstart --tiny     # seconds-scale smoke version (what the tests run)
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fmvla.paths import REPO_ROOT


@dataclass
class Budget:
    demos: int = 60
    vae_steps: int = 600
    policy_steps: int = 1500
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


def run_step(title: str, argv: list[str], step: int, total: int) -> float:
    print(f"\n=== [{step}/{total}] {title}\n$ {' '.join(shlex.quote(a) for a in argv)}", flush=True)
    start = time.monotonic()
    subprocess.run(argv, cwd=REPO_ROOT, check=True)
    took = time.monotonic() - start
    print(f"=== [{step}/{total}] done in {took / 60:.1f} min", flush=True)
    return took


def commands(out: Path, ckpts: Path, data: Path, b: Budget) -> list[tuple[str, list[str]]]:
    py = sys.executable
    trials = "{" + ",".join(f"{n}:{b.trials_per_target}" for n in (1, 2, 3)) + "}"
    steps = [("generate buttons demonstrations",
              [py, "generate.py", "task=buttons", f"num_demos={b.demos}", f"out={data}", f"workers={b.workers}",
               "progress=true"]),
             ("Stage 1: train the Force-VAE (CPU preset)",
              [py, "train.py", "+experiment=vae_stage1_cpu", f"data.files=[{data}]", f"trainer.max_steps={b.vae_steps}",
               f"paths.checkpoint_dir={ckpts}", f"hydra.run.dir={out}/vae_stage1", *b.extra_stage1])]
    for row, label in ROWS:
        stage2 = [py, "train.py", f"+experiment=paper/{row}", "task=buttons", "+preset=sim", "obs=lowdim",
                  f"data.files=[{data}]", f"trainer.max_steps={b.policy_steps}", f"paths.checkpoint_dir={ckpts}",
                  f"hydra.run.dir={out}/table/{row}", "evaluation.enabled=true", f"evaluation.trials={trials}",
                  f"evaluation.workers={b.workers}", *b.extra_stage2]
        if b.max_episode_s:
            stage2.append(f"evaluation.max_episode_s={b.max_episode_s}")
        steps.append((f"Stage 2: train + evaluate {label}", stage2))
    steps.append(("the results table", [py, "-m", "fmvla.eval.table", str(out / "table")]))
    return steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="seconds-scale budgets (a smoke test of every step)")
    ap.add_argument("--out", default="outputs/quickstart", help="where runs, evaluations and the table go")
    args = ap.parse_args(argv)
    budget = TINY if args.tiny else Budget()
    out = Path(args.out)
    ckpts = out / "checkpoints"
    data = out / "data" / "buttons.hdf5"
    steps = commands(out, ckpts, data, budget)
    start = time.monotonic()
    for i, (title, cmd) in enumerate(steps, 1):
        run_step(title, cmd, i, len(steps))
    print(f"\nquickstart finished in {(time.monotonic() - start) / 60:.1f} min")
    print(f"table: {out / 'table' / 'table1.md'}\nruns, plots, videos: {out}/  (wandb offline runs inside each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
