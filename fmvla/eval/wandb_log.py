"""An evaluation in wandb (offline by default): its scalars, the trial table, videos and wrench plots.

`eval.py` and the after-training evaluation of every Stage-2 run (fmvla.eval.after_training) log it as a
run of its own, into <eval out_dir>/wandb (`wandb sync <out_dir>/wandb/offline-run-*` uploads it later),
grouped with the training run so one project view holds both; the in-training evaluation
(fmvla.eval.callback) logs the same media into the training run, at its step.
"""

from __future__ import annotations

import json
from pathlib import Path


def _media(wandb, out_dir: Path, records: list[dict]) -> dict:
    videos = [wandb.Video(str(out_dir / r["video"]), caption=f"seed {r['seed']} target {r['target']}: "
                          f"{'success' if r['success'] else r['reason']}") for r in records if r.get("video")]
    plots = [wandb.Image(str(out_dir / r["wrench_plot"]), caption=f"seed {r['seed']} target {r['target']}")
             for r in records if r.get("wrench_plot")]
    return {**({"eval/videos": videos} if videos else {}), **({"eval/wrench": plots} if plots else {})}


def evaluation_media(out_dir: Path) -> dict:
    """An evaluation folder's trial table, videos and wrench plots, as wandb objects to log."""
    import wandb

    from fmvla.eval.runner import TRIALS_FILE

    records = [json.loads(line) for line in (out_dir / TRIALS_FILE).read_text().splitlines() if line.strip()]
    columns = ["seed", "target", "success", "reason", "duration_s", "steps", "events"]
    table = wandb.Table(columns=columns, data=[[r[c] if c != "events" else json.dumps(r[c]) for c in columns]
                                               for r in records])
    return {"eval/trials_table": table, **_media(wandb, out_dir, records)}


def log_to_wandb(metrics: dict, out_dir: Path, group: str | None, settings: dict) -> None:
    import wandb

    media = evaluation_media(out_dir)
    # a new run even when the training run of this process is still open (reinit), offline as every fmvla run
    run = wandb.init(mode="offline", dir=str(out_dir), project="fmvla", job_type="eval", group=group, reinit="create_new",
                     name=f"eval_{group or metrics['row']}", config={**settings, "checkpoint": metrics["checkpoint"]})
    scalars = {"eval/success_rate": metrics["success_rate"], "eval/successes": metrics["successes"],
               "eval/trials": metrics["trials"], "eval/mean_episode_s": metrics["mean_episode_s"],
               **{f"eval/success_rate/target_{t}": v["success_rate"] for t, v in metrics["by_target"].items()}}
    run.log({**scalars, **media})
    run.summary.update({**scalars, "failure_reasons": metrics["failure_reasons"]})
    run.finish()


def log_table1_to_wandb(csv_path: Path, out_dir: Path, group: str) -> Path:
    """A sweep's Table 1 (its table1.csv) as a wandb.Table, in an offline run of the sweep's group (the rows'
    runs share it, so the project view shows the table beside them); -> the offline run folder."""
    import csv

    import wandb

    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    run = wandb.init(mode="offline", dir=str(out_dir), project="fmvla", job_type="table", group=group,
                     name=f"table1_{Path(out_dir).name}", reinit="create_new")
    run.log({"table1": wandb.Table(columns=rows[0], data=rows[1:])})
    run.finish()
    return Path(run.dir).parent
