"""Train a Stage-1 VAE or a Stage-2 policy: `python train.py +experiment=vae_stage1` (see conf/experiment/)."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from fmvla.training import run_training

    result = run_training(cfg)
    print(f"run folder: {result['output_dir']}\nbest checkpoint: {result['best_checkpoint']}")
    return result["metrics"].get(cfg.optimized_metric)


if __name__ == "__main__":
    main()
