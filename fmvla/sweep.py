"""Run one Hydra job robustly: a failing job never kills a multirun, and a re-run sweep resumes.

`train.py` calls `run_job(cfg)`, which wraps `fmvla.training.run_training`:

* multirun (`python train.py -m ...`): an exception in a job is caught, its traceback written to
  `<job>/FAILED` and printed, and the job returns None, so the sweep goes on with the other jobs.
  A single run (no `-m`) lets the exception propagate: the user needs the error.
* resume: `conf/hydra/default.yaml` names each sweep job folder after the job's overrides (the
  `fmvla.job_dir` resolver below), not its index, so a job keeps its folder when the sweep is
  re-run. A successful job writes `<job>/DONE` (its result as JSON). Re-running the same command
  with `hydra.sweep.dir=<old sweep dir>` skips every job whose DONE exists and re-runs the failed
  and unfinished ones (from scratch: a job's partial checkpoints are not resumed).

* exit status: `ReportFailedJobsOnMultirunEnd` (a Hydra callback, conf/hydra/default.yaml) lists the
  FAILED jobs with their error line once every job has run, and `train.py` then exits 1, so a script
  or CI can tell a sweep with a failed job from a clean one.

Importing this module registers the resolver; it stays light (no torch) because Hydra callbacks
and launcher workers import it before any job runs.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from fmvla.resolvers import MAX_DIRNAME, job_dirname  # noqa: F401  (registers the resolvers; re-exported)
from fmvla.utils import write_text_atomic

DONE, FAILED = "DONE", "FAILED"


def _hydra_job():
    """This job's HydraConfig node, or None outside a Hydra run (e.g. configs composed by tests)."""
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def is_multirun() -> bool:
    from hydra.types import RunMode

    hc = _hydra_job()
    return hc is not None and hc.mode == RunMode.MULTIRUN


def _job_identity() -> dict:
    """What names this job's folder (and what DONE is checked against on a re-run)."""
    hc = _hydra_job()
    if hc is None:
        return {}
    return {"override_dirname": hc.job.override_dirname, "overrides": list(hc.overrides.task)}


def _rank() -> int:
    # DDP/SLURM ranks all run this wrapper (torchrun, srun with tasks_per_node = devices): one writes markers
    for key in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if key in os.environ:
            return int(os.environ[key])
    return 0


def completed_result(job_dir: Path) -> dict | None:
    """The stored result if `job_dir` holds a DONE written by this same job (same override_dirname)."""
    done = job_dir / DONE
    if not done.is_file():
        return None
    try:
        record = json.loads(done.read_text())
    except (OSError, json.JSONDecodeError):
        print(f"[fmvla.sweep] {done} is unreadable: re-running the job", file=sys.stderr)
        return None
    identity = _job_identity()
    if identity and record.get("override_dirname") != identity["override_dirname"]:
        print(f"[fmvla.sweep] {done} was written by another job ({record.get('override_dirname')!r}): "
              "re-running", file=sys.stderr)
        return None
    return record.get("result", {})


def _mark_done(job_dir: Path, result: dict) -> None:
    record = {**_job_identity(), "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "result": result}
    write_text_atomic(job_dir / DONE, json.dumps(record, indent=2, default=str))


def _mark_failed(job_dir: Path) -> str:
    tb = traceback.format_exc()
    rank = _rank()
    name = FAILED if rank == 0 else f"{FAILED}.rank{rank}"
    header = f"{time.strftime('%Y-%m-%d %H:%M:%S')} overrides: {_job_identity().get('overrides')}\n"
    job_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(job_dir / name, header + tb)
    return tb


def run_job(cfg: DictConfig, train_fn: Callable[[DictConfig], dict] | None = None) -> dict | None:
    """`train_fn(cfg)` (default: run_training) with the multirun failure handling and resume above."""
    if train_fn is None:
        from fmvla.training import run_training as train_fn
    job_dir = Path(cfg.paths.output_dir)
    multirun = is_multirun()
    if multirun:
        stored = completed_result(job_dir)
        if stored is not None:
            print(f"[fmvla.sweep] skipping {job_dir}: DONE (delete {DONE} to re-run it)")
            return stored
    try:
        result = train_fn(cfg)
    except Exception:
        if not multirun:
            raise
        tb = _mark_failed(job_dir)
        print(f"[fmvla.sweep] job FAILED, sweep continues: {job_dir / FAILED}\n{tb}", file=sys.stderr)
        return None
    if _rank() == 0:
        (job_dir / FAILED).unlink(missing_ok=True)  # an earlier failure of this job is fixed now
        _mark_done(job_dir, result)
    return result


def failed_jobs(sweep_dir: Path) -> list[tuple[Path, str]]:
    """(job folder, the error line of its traceback) for every job of the sweep that left FAILED."""
    found = []
    for marker in sorted(Path(sweep_dir).glob(f"*/{FAILED}")):
        lines = [line for line in marker.read_text(errors="replace").splitlines() if line.strip()]
        found.append((marker.parent, lines[-1].strip() if lines else "(empty FAILED file)"))
    return found


_LAST_SWEEP_FAILURES: list[tuple[Path, str]] = []


def last_sweep_failed() -> bool:
    """Whether the multirun that just ended in this process left a FAILED job (train.py's exit status)."""
    return bool(_LAST_SWEEP_FAILURES)


class ReportFailedJobsOnMultirunEnd(Callback):
    """At the end of a multirun: print each FAILED job's folder and error line, and remember them."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        _LAST_SWEEP_FAILURES[:] = failed_jobs(sweep_dir)
        if not _LAST_SWEEP_FAILURES:
            return
        total = sum(1 for p in sweep_dir.iterdir() if p.is_dir() and ((p / DONE).exists() or (p / FAILED).exists()))
        print(f"[fmvla.sweep] {len(_LAST_SWEEP_FAILURES)} of {total} jobs FAILED (tracebacks in <job>/{FAILED}; "
              f"re-run the command with hydra.sweep.dir={sweep_dir} to retry only those):", file=sys.stderr)
        for job, error in _LAST_SWEEP_FAILURES:
            print(f"  {job.name}: {error}", file=sys.stderr)
