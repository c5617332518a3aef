"""Shared fixtures: task configs composed by Hydra exactly as the entry points compose them."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")


def compose_generate(overrides=()):
    from hydra import compose, initialize_config_dir

    from fmvla.paths import CONF_DIR

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("generate", overrides=list(overrides))


@pytest.fixture(scope="session")
def buttons_cfg():
    return compose_generate(["task=buttons"]).task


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
