"""Compose the project's Hydra configs from code (scripts, benchmarks, tests) exactly as the entries do."""

from __future__ import annotations

import functools

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf, open_dict

import fmvla.resolvers  # noqa: F401  (the configs' ${fmvla.*} resolvers)
from fmvla.paths import CONF_DIR


def compose_config(config_name: str, overrides=()) -> DictConfig:
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(config_name, overrides=list(overrides))


def task_config(task: str, overrides: list[str] | tuple[str, ...] = ()) -> DictConfig:
    """The `task` group entry of `task` (env kwargs, expert ranges, eval protocol), with Hydra overrides
    such as "task.expert.dwell_s=[0.3,1.0]"."""
    return compose_config("generate", [f"task={task}", *overrides]).task


def task_env_and_expert_kwargs(task: str, overrides: list[str] | tuple[str, ...] = ()) -> tuple[dict, dict]:
    cfg = task_config(task, overrides)
    return OmegaConf.to_container(cfg.env, resolve=True), OmegaConf.to_container(cfg.expert, resolve=True)


def memory_names() -> list[str]:
    """Every memory variant: one YAML each in conf/memory/."""
    return sorted(f.stem for f in (CONF_DIR / "memory").glob("*.yaml"))


@functools.lru_cache(maxsize=1)
def memory_rows() -> dict[str, str]:
    """Memory name -> the Table-1 row id its YAML names, its own name when the file names none (read as
    plain YAML: no Hydra compose, so this works inside a running Hydra app, e.g. the sweep's table callback)."""
    return {name: str(OmegaConf.load(CONF_DIR / "memory" / f"{name}.yaml").get("row") or name)
            for name in memory_names()}


def memory_config(name: str, overrides=()) -> dict:
    """conf/memory/<name>.yaml composed (its defaults applied, interpolations resolved) as a plain dict."""
    cfg = compose_train_config([f"memory={name}", *overrides])
    return OmegaConf.to_container(cfg.memory, resolve=True)


def compose_train_config(overrides=(), output_dir=None) -> DictConfig:
    """`train.yaml` + overrides as `python train.py ...` would compose it, usable outside a Hydra run.

    The `${hydra:...}` interpolations need a live HydraConfig, so it is set here; `output_dir`
    replaces the timestamped run folder (tests and scripts pass a temporary one)."""
    from hydra.core.hydra_config import HydraConfig

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        del cfg["hydra"]  # like a real run: the job's config has no hydra node
    if output_dir is not None:
        cfg.paths.output_dir = str(output_dir)
    return cfg
