"""Evaluate a Stage-2 checkpoint with the paper's protocol: `python eval.py ckpt=PATH` (see conf/eval.yaml).

Writes trials.jsonl, metrics.json, videos/ and plots/ to out_dir (default <run>/eval), logs them to
wandb (offline) and prints a summary table; returns the success rate (what a Hydra sweeper maximises).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from fmvla.entry import report_known_errors


def default_out_dir(ckpt: Path) -> Path:
    """<run>/eval for a checkpoint inside a training run's checkpoints/, else this Hydra run's folder."""
    run = ckpt.parent.parent
    if ckpt.parent.name == "checkpoints" and ((run / ".hydra").is_dir() or (run / "metrics.json").is_file()):
        return run / "eval"
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    return ckpt.parent / f"eval_{ckpt.stem}"


def run(cfg: DictConfig) -> float:
    from fmvla.eval.runner import checkpoint_meta, evaluate, run_name, summary_table
    from fmvla.eval.wandb_log import log_to_wandb

    ckpt = Path(cfg.ckpt).resolve()
    out_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(ckpt)
    settings = {k: OmegaConf.to_container(cfg[k]) if OmegaConf.is_config(cfg[k]) else cfg[k]
                for k in ("trials", "seed_start", "execute_steps", "workers", "videos", "max_episode_s", "device",
                          "policy_server", "compile", "temporal_ensemble", "hold_latch_mm",
                          "sample_temperature", "gripper_temperature", "gripper_hold_s", "unstick_s")}
    metrics = evaluate(ckpt, out_dir=out_dir, progress=bool(cfg.progress), **settings)
    print(summary_table(metrics))
    print(f"outputs: {out_dir}")
    if cfg.wandb:
        log_to_wandb(metrics, out_dir, cfg.name or run_name(checkpoint_meta(ckpt)), settings)
    return metrics["success_rate"]


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
@report_known_errors
def main(cfg: DictConfig) -> float:
    return run(cfg)


if __name__ == "__main__":
    main()
