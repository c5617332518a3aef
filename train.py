"""Train a Stage-1 VAE or a Stage-2 policy: `python train.py +experiment=vae_stage1` (see conf/experiment/).

Sweeps: `python train.py -m ...`; a failing job leaves <job>/FAILED and the sweep goes on; at the end the
FAILED jobs are listed and the exit status is 1. Re-running the command with `hydra.sweep.dir=<old sweep
dir>` skips the jobs that left <job>/DONE (fmvla/sweep.py).
"""

from __future__ import annotations

import sys
import warnings

import hydra
from omegaconf import DictConfig

from fmvla.entry import report_known_errors

# module level on purpose: launcher workers (joblib, submitit) unpickle `main` and so import this,
# which registers the `fmvla.job_dir` resolver the sweep folder names need
from fmvla.sweep import run_job

# conf/hydra/launcher/joblib.yaml deliberately shadows the plugin's config of the same name (and is checked against it)
warnings.filterwarnings("ignore", message=r"\s*'hydra/launcher/joblib' is validated against ConfigStore schema")


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
@report_known_errors
def main(cfg: DictConfig) -> float | None:
    result = run_job(cfg)
    if result is None:  # a failed job of a multirun (see <job>/FAILED)
        return None
    print(f"run folder: {result['output_dir']}\nbest checkpoint: {result['best_checkpoint']}")
    return result["metrics"].get(cfg.optimized_metric)


if __name__ == "__main__":
    main()
    from fmvla.sweep import last_sweep_failed

    sys.exit(1 if last_sweep_failed() else 0)  # a multirun with a FAILED job: non-zero, after all jobs ran
