"""The run's checkpoint callback: best.ckpt by the monitored metric, and a last.ckpt that is always the latest.

Lightning 2.6's ModelCheckpoint rewrites last.ckpt only in a step that also saved a top-k checkpoint, so
once the monitored value stops improving, last.ckpt stays at the best step: a run stopped (max_time, a kill)
and resumed from last.ckpt silently repeated everything after its best validation.
"""

from __future__ import annotations

from lightning.pytorch.callbacks import ModelCheckpoint


class BestAndLatestCheckpoint(ModelCheckpoint):
    # the stock callback saves in one of these two hooks (epoch end when validation runs at the epoch's end):
    # last.ckpt is brought up to date in the same one, after it
    def on_validation_end(self, trainer, pl_module) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._should_save_on_train_epoch_end(trainer):
            self._save_latest(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self._should_save_on_train_epoch_end(trainer):
            self._save_latest(trainer)

    def _save_latest(self, trainer) -> None:
        # skipped when this step was saved already (a new best, with its last.ckpt), in fast_dev_run and sanity checks
        if self.save_last and not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
