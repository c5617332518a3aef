"""Roll the policy out during training: `callbacks=eval` (conf/callbacks/eval.yaml).

Every `every_n_steps` training steps the current weights go to a temporary checkpoint, `evaluate`
rolls it out into <run>/eval_step<N>/ on selection seeds (from fmvla.eval.runner.SELECTION_SEED_START,
disjoint from the protocol's test seeds, so the trials that report a policy are not the ones that
picked it), and `eval/success_rate` is logged: into the callback metrics
(so `ModelCheckpoint(monitor="eval/success_rate", mode="max")` keeps the best policy by success,
not by loss) and to every logger at that step; a wandb logger also gets the trial table, the videos and
the wrench plots (fmvla.eval.wandb_log).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import WandbLogger

from fmvla.policy.runtime import check_temperature


class EvaluationCallback(Callback):
    def __init__(self, every_n_steps: int, trials: dict | None = None, execute_steps: int = 10, workers: int = 2,
                 videos: int = 0, max_episode_s: float | None = None, device: str = "cpu",
                 compile: bool | str = "auto", temporal_ensemble: float | None = None,
                 sample_temperature: float = 1.0, gripper_temperature: float | None = None,
                 seed_start: int | None = None):
        from fmvla.eval.runner import SELECTION_SEED_START

        if every_n_steps < 1:
            raise ValueError(f"EvaluationCallback: every_n_steps must be >= 1, got {every_n_steps}")
        seed_start = SELECTION_SEED_START if seed_start is None else int(seed_start)
        self.every_n_steps = int(every_n_steps)
        self.settings = {"trials": dict(trials) if trials is not None else None, "execute_steps": int(execute_steps),
                         "workers": int(workers), "videos": int(videos), "max_episode_s": max_episode_s,
                         "device": device, "compile": compile, "temporal_ensemble": temporal_ensemble,
                         "sample_temperature": check_temperature(sample_temperature),
                         "gripper_temperature": check_temperature(gripper_temperature, "gripper_temperature",
                                                                  none_ok=True),
                         "seed_start": seed_start}
        self._last_step = -1
        self.last_metrics: dict | None = None
        self.last_out_dir: Path | None = None

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch,
                           batch_idx: int) -> None:
        step = trainer.global_step
        # with gradient accumulation several batches share a step: evaluate it once
        if step == 0 or step % self.every_n_steps or step == self._last_step or trainer.sanity_checking:
            return
        self._last_step = step
        rate = self._evaluate(trainer, step)
        # logger=False: the loggers get it below at this exact step, not at the next log_every_n_steps boundary
        pl_module.log("eval/success_rate", rate, on_step=True, on_epoch=False, logger=False)
        self._log_to_loggers(trainer, step)

    def _evaluate(self, trainer: L.Trainer, step: int) -> float:
        """Save (all ranks take part), evaluate on rank 0, share the rate so every rank's checkpoint agrees."""
        from fmvla.eval.runner import evaluate

        out_dir = self.last_out_dir = Path(trainer.default_root_dir) / f"eval_step{step}"
        ckpt = out_dir / ".policy.ckpt"
        # a full save, not weights_only: only then do callbacks' on_save_checkpoint hooks run, and a weight
        # EMA (callbacks.weight_ema) puts the averaged weights, the ones best.ckpt keeps, into the file
        trainer.save_checkpoint(ckpt, weights_only=False)
        rate = 0.0
        if trainer.is_global_zero:
            try:
                self.last_metrics = evaluate(ckpt, out_dir=out_dir, progress=False, **self.settings)
            finally:
                ckpt.unlink(missing_ok=True)  # a temporary copy: ModelCheckpoint keeps the ones worth keeping
            rate = float(self.last_metrics["success_rate"])
        return float(trainer.strategy.broadcast(rate, src=0))

    def _log_to_loggers(self, trainer: L.Trainer, step: int) -> None:
        if not trainer.is_global_zero or self.last_metrics is None:
            return
        m = self.last_metrics
        scalars = {"eval/success_rate": m["success_rate"], "eval/mean_episode_s": m["mean_episode_s"],
                   **{f"eval/success_rate_target_{t}": v["success_rate"] for t, v in m["by_target"].items()}}
        media = None
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                from fmvla.eval.wandb_log import evaluation_media

                media = media or evaluation_media(self.last_out_dir)
                logger.log_metrics({**scalars, **media}, step=step)
            else:
                logger.log_metrics(scalars, step=step)
