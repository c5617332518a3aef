"""Generate a task's demonstrations: `python generate.py task=buttons num_demos=350 workers=2`."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from fmvla.entry import report_known_errors


@hydra.main(version_base="1.3", config_path="conf", config_name="generate")
@report_known_errors
def main(cfg: DictConfig) -> float:
    from fmvla.data.generate import generate_dataset

    env_kwargs = OmegaConf.to_container(cfg.task.env, resolve=True)
    env_kwargs["render"] = bool(cfg.render)
    report = generate_dataset(
        task=cfg.task.name,
        out=cfg.out,
        num_demos=int(cfg.num_demos),
        env_kwargs=env_kwargs,
        expert_config=OmegaConf.to_container(cfg.task.expert, resolve=True),
        workers=int(cfg.workers),
        seed_start=int(cfg.seed_start),
        valid_fraction=float(cfg.valid_fraction),
        overwrite=bool(cfg.overwrite),
        progress=bool(cfg.progress),
    )
    print("\n".join(report.lines()))
    if cfg.plot_first and not report.already_complete:
        from fmvla.viz.wrench_plot import plot_demo_wrench

        print(f"plot: {plot_demo_wrench(cfg.out, 0, channel=cfg.plot_channel)}")
    return report.success_rate


if __name__ == "__main__":
    main()
