"""Shared fixtures: task configs composed by Hydra exactly as the entry points compose them."""

from __future__ import annotations

import contextlib
import os
import threading

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
if os.environ.get("PYTEST_XDIST_WORKER"):  # `make test` runs one worker per core: one thread each, no oversubscription
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")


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


TINY_VAE_NET = ["model.net.width=32", "model.net.self_blocks=1", "model.net.self_heads=2",
                "model.net.self_head_dim=16", "model.net.enc_cross_head_dim=16", "model.net.dec_heads=2",
                "model.net.latent_dim=8"]


def tiny_stage1_overrides(data_path, *extra):
    """A real Stage-1 run shrunk to seconds: tiny VAE, 2-item batches, short pre-pad, CSV logging only."""
    return [f"data.files=[{data_path}]", "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2",
            "data.prepad_max=50", "logger=csv", "publish_to=null", *TINY_VAE_NET, *extra]


@pytest.fixture(scope="session")
def tiny_vae_checkpoints(tiny_dataset, tmp_path_factory):
    """Real Force-VAE and State-VAE checkpoints (4 training steps each) on the tiny dataset: {kind: path}."""
    from fmvla.config import compose_train_config
    from fmvla.training import run_training

    path, _ = tiny_dataset
    out = {}
    for kind, experiment in (("force", "vae_stage1_cpu"), ("state", "state_vae_stage1_cpu")):
        run_dir = tmp_path_factory.mktemp(f"{kind}_vae")
        cfg = compose_train_config([f"+experiment={experiment}", *tiny_stage1_overrides(
            path, "data.steps_per_epoch=2", "trainer.max_steps=4", "model.decode_frames=16")], run_dir)
        out[kind] = run_training(cfg)["last_checkpoint"]
    return out


@pytest.fixture(scope="session")
def tiny_rgb_dataset(tiny_dataset, tmp_path_factory):
    """The tiny dataset with real 64x64 head + wrist images rendered from its stored states."""
    from fmvla.data.rerender import rerender_dataset

    path, _ = tiny_dataset
    out = tmp_path_factory.mktemp("rgb") / "buttons.hdf5"
    rerender_dataset(path, out, height=64, width=64, progress=False)
    return out


@contextlib.contextmanager
def _serving(ckpt, **options):
    """A real policy server for `ckpt` on a free localhost port, in a thread, for the block's duration."""
    from fmvla.serve.server import serve

    holder = []
    started = threading.Event()
    thread = threading.Thread(target=serve, args=(ckpt,), daemon=True,
                              kwargs={"port": 0, "on_start": lambda s: (holder.append(s), started.set()), **options})
    thread.start()
    assert started.wait(60), "the server did not start"
    port = holder[0].socket.getsockname()[1]
    try:
        yield {"url": f"ws://127.0.0.1:{port}", "port": port, "ckpt": ckpt}
    finally:
        holder[0].shutdown()
        thread.join(10)


@pytest.fixture(scope="session")
def serving():
    """`with serving(ckpt, **serve_options) as s:` s["url"] is a live server of that checkpoint."""
    return _serving
