"""Shared fixtures: task configs composed by Hydra exactly as the entry points compose them."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")


@pytest.fixture(scope="session")
def buttons_cfg():
    from fmvla.config import task_config

    return task_config("buttons")


@pytest.fixture(scope="session")
def buttons_env_kwargs(buttons_cfg):
    from omegaconf import OmegaConf

    return OmegaConf.to_container(buttons_cfg.env, resolve=True)


@pytest.fixture(scope="session")
def buttons_expert_cfg(buttons_cfg):
    from omegaconf import OmegaConf

    return OmegaConf.to_container(buttons_cfg.expert, resolve=True)


@pytest.fixture(scope="module")
def buttons_env(buttons_env_kwargs):
    from fmvla.tasks.registry import make_env

    env = make_env("buttons", **buttons_env_kwargs)
    yield env
    env.close()
