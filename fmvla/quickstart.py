"""The quickstart (`make run`): the paper's pipeline end to end on the buttons task, at CPU scale.

  1. generate buttons demonstrations (real MuJoCo, scripted expert)
  2. training: Stage 1 (the Force-VAE, CPU preset, published) on both cores, then Stage 2 of the
     memoryless pi0.5 beside FM-VLA (sim preset, low-dim observations, the short prefix), one torch thread
     each; each policy then evaluated with the paper's protocol
  3. the report: both rows on buttons with 95% intervals and Fisher's p (quickstart.md), a figure
     (quickstart.png), a JSON summary with the wall time per stage and job (quickstart.json), and Table 1

Every job is the command a user would type (printed before it runs); its output goes to
<out>/logs/<stage>_<job>.log, and a progress line with the expected remaining time is printed while it
runs. A failing job stops the quickstart with its stage, its name and log file. Re-running continues: finished jobs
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
    # FM-VLA's VAE latents cached with this many pre-pad draws per demo (data.memory_cache_draws); 0: encoded in
    # every step (at 8000 steps cached latents scored 15/36 against 12/36 encoded, 1.33x the steps/min)
    latent_draws: int = 0
    # both rows: training windows near a click drawn this many times as often (data.near_event_weight; 1: uniform)
    near_event_weight: float = 1.0
    seed: int = 0  # both rows' training seed (a repeat of a budget at another seed changes only this)
    # expected wall seconds per job on 2 cores: the progress line's estimate until the job's own progress
    # gives a better one
    expected_s: tuple = ()
    extra_stage1: tuple = ()
    extra_stage2: tuple = ()

    def expected(self, job: str) -> float:
        return dict(self.expected_s)[job]

    def resized(self, **sizes: float | None) -> Budget:
        """This budget with some of demos / vae_steps / policy_steps / trials_per_target / near_event_weight /
        seed changed (None keeps one), named '<name>-custom', its expected times scaled with what drives them."""
        sizes = {k: v for k, v in sizes.items() if v is not None and v != getattr(self, k)}
        if not sizes:
            return self
        for key, value in sizes.items():
            least, what = {"near_event_weight": (1.0, "a number >= 1 (1: uniform)"),
                           "seed": (0, "an integer >= 0")}.get(key, (1, "a positive integer"))
            if not value >= least:
                raise StageFailed(f"--{key.replace('_', '-')}={value}: expected {what}")
        driver = {"demonstrations": "demos", "force_vae": "vae_steps", "pi05": "policy_steps",
                  "fm_vla": "policy_steps"}
        expected = tuple((job, s * sizes[driver[job]] / getattr(self, driver[job]) if driver.get(job) in sizes
                          else s) for job, s in self.expected_s)
        return dataclasses.replace(self, name=f"{self.name}-custom", expected_s=expected, **sizes)


# FULL: the paper's 350 buttons demos, a 3500-step VAE and 16000 Stage-2 steps, where FM-VLA led pi0.5 16/36
# to 3/36 (experiments/README.md, "350 demos"); with 150 demos it led by only 4-10 trials of 36, and with a
# 2500-step VAE and 10000 steps FM-VLA's validation loss was still falling and it scored 6/36 against 7/36.
# Its times are its timed fresh-clone run's, job by job on 2 cores (53.4 min with the install; FM-VLA 13/36
# vs pi0.5 4/36), which a run rescales by its own pace (Pace); QUICK's are session 16's candidate-A rates
FULL = Budget("full", demos=350, vae_steps=3500, policy_steps=16000, trials_per_target=12, latent_draws=4,
              expected_s=(("demonstrations", 780.0), ("force_vae", 540.0), ("pi05", 1650.0), ("fm_vla", 1740.0),
                          ("tables", 30.0)))
QUICK = Budget("quick", demos=100, vae_steps=1500, policy_steps=3000, trials_per_target=6,
               expected_s=(("demonstrations", 330.0), ("force_vae", 245.0), ("pi05", 460.0), ("fm_vla", 620.0),
                           ("tables", 30.0)))
TINY = Budget("tiny", demos=3, vae_steps=3, policy_steps=3, trials_per_target=1, max_episode_s=3.0, latent_draws=2,
              expected_s=(("demonstrations", 20.0), ("force_vae", 20.0), ("pi05", 30.0), ("fm_vla", 30.0),
                          ("tables", 5.0)),
              extra_stage1=("data.batch_size=2", "data.prepad_max=50", "model.net.width=32", "model.net.self_blocks=1",
                            "data.steps_per_epoch=3", "data.num_workers=0"),
              extra_stage2=("data.batch_size=2", "data.steps_per_epoch=3", "data.num_workers=0",
                            "data.val_items=4", "backbone.lm.depth=1", "backbone.expert.depth=1",
                            # compiling costs more than 3 steps gain (tests/lit/test_vla_stage2.py runs it)
                            "model.compile_training=false"))

ROWS = {"pi05": "pi0.5 (no memory)", "fm_vla": "FM-VLA (force memory)"}
# both rows' prefix: one id per instruction word and one continuous state token, ~1.8x the Stage-2 samples
# per CPU-second of the sim preset's bytes + 16 state bins (experiments/README.md, "a shorter prefix")
SHORT_PREFIX = ("backbone.tokenizer=words", "model.policy.state_tokens=continuous")
# both rows' training steps through torch.compile: the same model and loss, more steps per CPU-second
# (experiments/README.md, "Stage-2 step time"); without a C++ compiler they run eager, with a warning
COMPILED = ("model.compile_training=true",)
CORES = 2  # the machine the budgets are sized for: at most this many one-thread jobs run at once
RECORD_PATH = REPO_ROOT / "experiments" / "tables" / "quickstart.json"  # make run RECORD=1: the measured run


class StageFailed(RuntimeError):
    pass


@dataclass
class Job:
    key: str
    argv: Callable[[], list[str]]  # built at launch: a resumed run adds its last checkpoint
    log: Path
    progress: Callable[[], float]  # 0..1 from the job's own files
    done: Callable[[], bool]  # finished before: not run again
    expected_s: float
    after: tuple[str, ...] = ()  # jobs of the same stage that must have finished first
    cores: int = 1


@dataclass
class Stage:
    key: str
    title: str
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
    """Seconds left: at the pace of this start (a resumed job began at start_fraction), once there is
    some of it; before that, what is left of the expected time."""
    done_now = fraction - start_fraction
    if done_now >= 0.05 * (1 - start_fraction):
        return elapsed * (1 - fraction) / done_now
    return max(expected * (1 - start_fraction) - elapsed, 0.0)


class Pace:
    """This machine's speed against the one the budgets' expected times come from: the measured over the
    expected wall seconds of the jobs this run has finished from their start. It scales the expected
    time of what has not started yet (2-core machines here have differed ~2x)."""

    def __init__(self):
        self.measured_s = self.expected_s = 0.0

    def add(self, measured_s: float, expected_s: float) -> None:
        self.measured_s += measured_s
        self.expected_s += expected_s

    @property
    def factor(self) -> float:
        return min(max(self.measured_s / self.expected_s, 0.2), 5.0) if self.expected_s > 0 else 1.0


class _Running:
    def __init__(self, job: Job, pace: Pace):
        self.job, self.start, self.start_fraction, self.pace = job, time.monotonic(), job.progress(), pace
        argv = job.argv()
        job.log.parent.mkdir(parents=True, exist_ok=True)
        print(f"$ {_show(argv)}\n  (output: {job.log})", flush=True)
        with open(job.log, "a") as f:
            self.proc = subprocess.Popen(argv, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT)

    def remaining(self) -> float:
        return _remaining(time.monotonic() - self.start, self.job.progress(), self.start_fraction,
                          self.job.expected_s * self.pace.factor)


def _critical_path(jobs: dict[str, Job], own: dict[str, float]) -> float:
    """Seconds until every job is done: the longest chain of `after` dependencies (the budgets never run
    more jobs at once than there are cores, so chains are what waits)."""
    memo: dict[str, float] = {}

    def left(key: str) -> float:
        if key not in memo:
            memo[key] = own.get(key, 0.0) + max((left(a) for a in jobs[key].after if a in jobs), default=0.0)
        return memo[key]

    return max((left(k) for k in jobs), default=0.0)


def expected_wall(jobs: dict[str, Job], factor: float = 1.0) -> float:
    """The expected seconds of a stage's jobs, none started yet, at `factor` times the budget's times."""
    return _critical_path(jobs, {k: factor * j.expected_s for k, j in jobs.items()})


def run_stage(stage: Stage, index: int, total: int, poll_s: float, cores: int = CORES,
              pace: Pace | None = None) -> dict:
    """Run a stage's jobs, each once the jobs it comes after are done, at most `cores` cores' worth at once,
    with a progress line every poll_s (its time left at `pace`, which each job finished from its start
    updates); -> {"wall_s", "skipped", "jobs": {key: {"wall_s", "skipped"}}}."""
    pace = pace if pace is not None else Pace()
    head, short = f"[{index}/{total}] {stage.title}", f"[{index}/{total}] {stage.key}"
    jobs = {j.key: j for j in stage.jobs()}
    results = {k: {"wall_s": 0.0, "skipped": True} for k, j in jobs.items() if j.done()}
    if len(results) == len(jobs):
        print(f"\n=== {head}: done before, skipped", flush=True)
        return {"wall_s": 0.0, "skipped": True, "jobs": results}
    todo = {k: j for k, j in jobs.items() if k not in results}
    at_pace = f", at {pace.factor:.1f}x the budget's times as measured so far" if abs(pace.factor - 1) > 0.1 else ""
    print(f"\n=== {head} (expected ~{expected_wall(todo, pace.factor) / 60:.0f} min{at_pace})", flush=True)
    running: dict[str, _Running] = {}
    start = time.monotonic()
    failed = None
    try:
        while todo or running:
            for key, job in list(todo.items()):  # start what may start
                ready = all(a in results for a in job.after)
                if ready and sum(r.job.cores for r in running.values()) + job.cores <= max(cores, job.cores):
                    running[key] = _Running(todo.pop(key), pace)
            time.sleep(poll_s)
            for key, r in list(running.items()):
                code = r.proc.poll()
                if code is None:
                    continue
                del running[key]
                if code != 0:
                    failed = (r.job, code)
                    break
                results[key] = {"wall_s": round(time.monotonic() - r.start, 1), "skipped": False}
                if r.start_fraction == 0:  # a resumed job's wall covers only part of its expected time
                    pace.add(results[key]["wall_s"], r.job.expected_s)
                print(f"  {short}: {key} done in {results[key]['wall_s'] / 60:.1f} min", flush=True)
            if failed:
                break
            if not todo and not running:
                break
            if todo and not running and not any(all(a in results for a in j.after) for j in todo.values()):
                raise StageFailed(f"stage {index}/{total} '{stage.title}': jobs {sorted(todo)} wait on jobs that "
                                  "are not in the stage")
            left = {k: r.job for k, r in running.items()} | todo
            own = {k: r.remaining() for k, r in running.items()} | {k: pace.factor * j.expected_s
                                                                     for k, j in todo.items()}
            shown = ", ".join(f"{k} {100 * r.job.progress():.0f}%" for k, r in running.items())
            print(f"  {short}: {(time.monotonic() - start) / 60:5.1f} min, {shown or 'starting'}, "
                  f"~{_critical_path(left, own) / 60:.0f} min left", flush=True)
    finally:
        for r in running.values():  # a failure or an interrupt: the others stop too (a re-run resumes them)
            if r.proc.poll() is None:
                r.proc.terminate()
        for r in running.values():
            r.proc.wait()
    if failed:
        job, code = failed
        tail = job.log.read_text(errors="replace").splitlines()[-15:] if job.log.is_file() else []
        raise StageFailed(f"stage {index}/{total} '{stage.title}' failed: job {job.key} (exit {code}); its log: "
                          f"{job.log}\n" + "\n".join(f"  | {line}" for line in tail))
    took = time.monotonic() - start
    print(f"=== {head}: done in {took / 60:.1f} min", flush=True)
    return {"wall_s": round(took, 1), "skipped": False, "jobs": results}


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
        return [Job("demonstrations", lambda: argv, logs / "1_demonstrations.log",
                    lambda: len(list(parts.glob("seed_*.hdf5"))) / b.demos, data.is_file,
                    b.expected("demonstrations"), cores=b.workers)]

    def vae_argv():
        return [py, "train.py", "+experiment=vae_stage1_cpu", f"data.files=[{data}]", f"torch_threads={CORES}",
                f"trainer.max_steps={b.vae_steps}", f"paths.checkpoint_dir={ckpts}", f"hydra.run.dir={vae_dir}",
                *b.extra_stage1, *resume(vae_dir)]

    trials = "{" + ",".join(f"{n}:{b.trials_per_target}" for n in (1, 2, 3)) + "}"
    eval_trials = 3 * b.trials_per_target

    def row_dir(row: str) -> Path:
        return out / "table" / row

    def row_done(row: str) -> bool:
        return (row_dir(row) / "eval" / "metrics.json").is_file()

    def row_argv(row: str) -> list[str]:
        # FM-VLA, the longer of the two, evaluates once pi0.5 is done: its rollouts get both cores
        workers = CORES if row == "fm_vla" else 1
        cached = [f"data.memory_cache_draws={b.latent_draws}"] if row == "fm_vla" and b.latent_draws else []
        argv = [py, "train.py", f"+experiment=paper/{row}", "task=buttons", "+preset=sim", "obs=lowdim",
                *SHORT_PREFIX, *COMPILED, *cached, f"data.files=[{data}]", f"trainer.max_steps={b.policy_steps}",
                f"seed={b.seed}", f"data.near_event_weight={b.near_event_weight}",
                f"paths.checkpoint_dir={ckpts}", f"hydra.run.dir={row_dir(row)}", "evaluation.enabled=true",
                f"evaluation.trials={trials}", f"evaluation.workers={workers}", *b.extra_stage2,
                *resume(row_dir(row))]
        return argv + ([f"evaluation.max_episode_s={b.max_episode_s}"] if b.max_episode_s else [])

    def train_jobs():
        # the Force-VAE first, on both cores (a Stage-1 step is ~1.5x faster on 2 threads than on 1), then the
        # two policies side by side, one thread each: FM-VLA is the critical path, so it must not wait for
        # a VAE trained on one core beside pi0.5 (pi0.5, the cheaper row, would only have idled later)
        jobs = [Job("force_vae", vae_argv, logs / "2_force_vae.log", lambda: latest_step(vae_dir) / b.vae_steps,
                    vae_ckpt.is_file, b.expected("force_vae"), cores=CORES)]
        for row in ROWS:
            d = row_dir(row)
            jobs.append(Job(row, lambda row=row: row_argv(row), logs / f"2_{row}.log",
                            lambda d=d: 0.8 * min(latest_step(d) / b.policy_steps, 1.0)
                            + 0.2 * _lines(d / "eval" / "trials.jsonl") / eval_trials,
                            lambda row=row: row_done(row), b.expected(row), after=("force_vae",)))
        return jobs

    def report_jobs():
        return [Job("tables", lambda: [py, "-m", "fmvla.eval.table", str(out / "table")], logs / "3_tables.log",
                    lambda: 0.0, lambda: False, b.expected("tables"))]

    return [
        Stage("demonstrations", f"generate {b.demos} buttons demonstrations", data_jobs),
        Stage("training", f"Stage 1 (the Force-VAE, {b.vae_steps} steps), then pi0.5 beside FM-VLA: Stage 2 "
              f"({b.policy_steps} steps) and {eval_trials} trials each", train_jobs),
        Stage("tables", "Table 1 from the evaluations", report_jobs),
    ]


def check_budget(out: Path, b: Budget) -> None:
    """A folder holds one budget's stages (a re-run continues them): refuse to mix another budget's in."""
    path = out / "budget.json"
    mine = dataclasses.asdict(b)
    if path.is_file():
        # a folder written before a field existed ran that field's default
        defaults = {f.name: f.default for f in dataclasses.fields(Budget) if f.default is not dataclasses.MISSING}
        held = json.loads(json.dumps(defaults)) | json.loads(path.read_text())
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
    size.add_argument("--quick", action="store_true", help="a shorter run (~20 min by the measured rates): see the pipeline turn")
    size.add_argument("--tiny", action="store_true", help="seconds-scale budgets (a smoke test of every stage)")
    ap.add_argument("--out", default=None, help="where runs, evaluations and the report go (default: "
                    "outputs/quickstart, or outputs/quickstart_<quick|tiny>)")
    ap.add_argument("--record", nargs="?", const=str(RECORD_PATH), default=None, metavar="PATH",
                    help=f"also write the summary to PATH (default {RECORD_PATH.relative_to(REPO_ROOT)}: the measured run)")
    for key, what in (("demos", "buttons demonstrations"), ("vae_steps", "Stage-1 steps"),
                      ("policy_steps", "Stage-2 steps per row"), ("trials_per_target", "trials per N per row")):
        ap.add_argument(f"--{key.replace('_', '-')}", type=int, default=None,
                        help=f"{what} instead of the budget's (a bigger machine, a longer run)")
    ap.add_argument("--near-event-weight", type=float, default=None, metavar="W",
                    help="both rows draw the training windows near a click W times as often (1: uniform)")
    ap.add_argument("--seed", type=int, default=None, help="both rows' training seed (a repeat of the budget)")
    args = ap.parse_args(argv)
    b = TINY if args.tiny else QUICK if args.quick else FULL
    out = Path(args.out or ("outputs/quickstart" if b is FULL else f"outputs/quickstart_{b.name}"))
    try:
        b = b.resized(demos=args.demos, vae_steps=args.vae_steps, policy_steps=args.policy_steps,
                      trials_per_target=args.trials_per_target, near_event_weight=args.near_event_weight,
                      seed=args.seed)
        check_budget(out, b)
    except StageFailed as e:
        print(f"quickstart: {e}", file=sys.stderr)
        return 2
    plan = stages(out, b)
    expected = sum(expected_wall({j.key: j for j in stage.jobs()}) for stage in plan)
    print(f"quickstart ({b.name}): {len(plan)} stages, expected ~{expected / 60:.0f} min on the budget's 2-core machine "
          "(the progress lines re-estimate at this machine's pace); "
          f"output under {out}/", flush=True)
    results, pace = {}, Pace()
    try:
        for i, stage in enumerate(plan, 1):
            results[stage.key] = run_stage(stage, i, len(plan), poll_s=2.0 if args.tiny else 30.0, pace=pace)
    except StageFailed as e:
        print(f"\nquickstart stopped: {e}\nfix the cause and re-run: finished stages are kept", file=sys.stderr)
        return 1
    from fmvla.eval.quickstart_report import write_report

    summary = write_report({row: out / "table" / row for row in ROWS}, ROWS, out, results,
                           budget=dataclasses.asdict(b))
    if args.record:
        from fmvla.utils import write_json_atomic

        record = Path(args.record)
        record.parent.mkdir(parents=True, exist_ok=True)  # a fresh clone has no experiments/tables yet
        write_json_atomic(record, summary, indent=2)
    print(last_screen(out, summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
