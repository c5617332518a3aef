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


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, buttons_env_kwargs, buttons_expert_cfg):
    """A real 3-demo buttons dataset generated once per test session: (path, GenerationReport)."""
    from fmvla.data.generate import generate_dataset

    out = tmp_path_factory.mktemp("gen") / "buttons.hdf5"
    report = generate_dataset(task="buttons", out=out, num_demos=3, env_kwargs=buttons_env_kwargs,
                              expert_config=buttons_expert_cfg, workers=2, progress=False)
    return out, report
