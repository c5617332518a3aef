"""Evaluate a training run's checkpoint right after it trained (`evaluation.enabled: true`, on for Stage 2).

    result["evaluation"] = evaluate_run(cfg, result)   # in fmvla.training.run_training, after fit

The best checkpoint (else the last) is rolled out into <run>/eval/ with `cfg.evaluation`'s settings,
where fmvla.eval.table finds it (<job>/eval/metrics.json) when a multirun ends.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf


def evaluation_settings(cfg: DictConfig) -> dict:
    ev = cfg.get("evaluation") or {}
    trials = ev.get("trials")
    return {"trials": OmegaConf.to_container(trials) if OmegaConf.is_config(trials) else trials,
            "execute_steps": int(ev.get("execute_steps", 10)), "workers": int(ev.get("workers", 2)),
            "videos": int(ev.get("videos", 3)), "max_episode_s": ev.get("max_episode_s"),
            "device": str(ev.get("device", "cpu")), "compile": ev.get("compile", "auto"),
            "temporal_ensemble": ev.get("temporal_ensemble"),
            "sample_temperature": ev.get("sample_temperature", 1.0),
            "gripper_temperature": ev.get("gripper_temperature"),
            "hold_latch_mm": ev.get("hold_latch_mm"), "gripper_hold_s": ev.get("gripper_hold_s"),
            "unstick_s": ev.get("unstick_s")}


def evaluate_run(cfg: DictConfig, result: dict) -> dict | None:
    """The run's evaluation metrics (also in <run>/eval/metrics.json), or None when evaluation is off."""
    ev = cfg.get("evaluation") or {}
    if not ev.get("enabled", False):
        return None
    ckpt = result.get("best_checkpoint") or result.get("last_checkpoint")
    if cfg.get("trainer", {}).get("fast_dev_run") or not ckpt:
        print("evaluation: skipped (the run wrote no checkpoint: fast_dev_run?)")
        return None
    from fmvla.eval.runner import evaluate, summary_table

    out_dir = Path(cfg.paths.output_dir) / "eval"
    settings = evaluation_settings(cfg)
    metrics = evaluate(ckpt, out_dir=out_dir, **settings)
    print(summary_table(metrics))
    wandb_logger = (cfg.get("logger") or {}).get("wandb")
    if wandb_logger:  # the run logs to wandb: its evaluation does too, in the run's group
        from fmvla.eval.wandb_log import log_to_wandb

        log_to_wandb(metrics, out_dir, wandb_logger.get("group"), settings)
    return metrics
