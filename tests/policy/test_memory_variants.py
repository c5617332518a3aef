"""A memory variant is one module plus one YAML: a toy kind defined outside fmvla trains, checkpoints, loads
and acts online through the registry alone; and the registry's errors name what is wrong."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

from fmvla.config import compose_train_config, memory_names, memory_rows
from fmvla.policy.config import MemoryConfig
from fmvla.policy.memories import kind_class, memory_kind, registered

TOY_MODULE = '''
"""A toy memory: the mean of the wrench history so far, as one token."""
import torch
from torch import nn

from fmvla.policy.memories import MemoryKind


class MeanEncoder(nn.Module):
    num_tokens, out_dim = 1, 6

    def forward(self, frames, mask):
        m = mask[..., None].to(frames.dtype)
        return ((frames * m).sum(1) / m.sum(1).clamp_min(1.0))[:, None]


class MeanForceMemory(MemoryKind):
    name = "toy_mean"
    histories = ("force",)
    built = 0

    def build(self, cfg, vae):
        MeanForceMemory.built += 1
        return MeanEncoder()
'''

TOY_YAML = """
defaults:
  - none
name: toy_mean
row: toy_mean
long_history: force
encoder: toy_mean_memory.MeanForceMemory
state_window: true
"""


@pytest.fixture()
def toy_variant(tmp_path, monkeypatch):
    """The variant's two files, outside the package: a module on sys.path and a YAML on Hydra's search path."""
    code, conf = tmp_path / "code", tmp_path / "conf" / "memory"
    code.mkdir()
    conf.mkdir(parents=True)
    (code / "toy_mean_memory.py").write_text(textwrap.dedent(TOY_MODULE))
    (conf / "toy_mean.yaml").write_text(TOY_YAML)
    monkeypatch.syspath_prepend(str(code))
    return tmp_path / "conf"


def test_a_toy_variant_trains_checkpoints_and_acts_online_from_one_module_and_one_yaml(
        toy_variant, tiny_dataset, tmp_path, buttons_env_kwargs):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env
    from fmvla.training import run_training

    cfg = compose_train_config(["+experiment=paper/pi05", "memory=toy_mean", f"hydra.searchpath=[file://{toy_variant}]",
                                "task=buttons", "obs=lowdim", "+preset=sim", "logger=csv", "data.num_workers=0",
                                "data.batch_size=2", "data.val_batch_size=2", "data.val_items=4",
                                "data.prepad_max_frames=30", f"data.files=[{tiny_dataset[0]}]", "trainer.max_steps=2",
                                "data.steps_per_epoch=2", "evaluation.enabled=false"], tmp_path / "run")
    assert cfg.memory.encoder == "toy_mean_memory.MeanForceMemory" and cfg.row == "toy_mean"
    result = run_training(cfg)
    assert result["global_step"] == 2 and np.isfinite(result["metrics"]["train/loss"])

    policy = load_policy(result["last_checkpoint"])
    toy = policy.model.memory
    assert type(toy.kind).__name__ == "MeanForceMemory" and toy.num_tokens == 1
    # the training items carried the history the kind declared (and the state window the YAML switched on)
    assert set(policy.window["fields"]) == {"force_history", "state_window"}
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=5)
    policy.reset()
    chunk = policy.act(obs)
    for a in chunk[:3]:
        obs, _, _, _ = env.step(a)
        policy.observe(obs)
    batch = policy._batch(obs["instruction"])
    env.close()
    # online, the default HistoryMemory handed the encoder every processed frame so far (no stream)
    assert batch["force_history"].shape[1] == policy._memory.seen == len(policy._force_frames) > 0
    assert torch.isfinite(toy(batch)).all()


def test_every_memory_yaml_names_its_row_and_a_registered_kind():
    rows = memory_rows()
    assert set(rows) == set(memory_names()) and rows["fm_vae"] == "fm_vla" and rows["none"] == "pi05"
    for name in memory_names():
        fields = compose_train_config([f"memory={name}"]).memory
        if fields.encoder != "none":
            assert fields.encoder in registered()


def test_registry_errors_name_the_field_and_what_is_registered():
    with pytest.raises(ValueError, match=r"memory.encoder: 'lstm' is not a memory kind; registered: .*'gru'"):
        MemoryConfig(name="x", long_history="force", encoder="lstm")
    with pytest.raises(ValueError, match="names no importable class"):
        MemoryConfig(name="x", long_history="force", encoder="no_such_module.Kind")
    with pytest.raises(ValueError, match="not a fmvla.policy.memories.MemoryKind subclass"):
        MemoryConfig(name="x", long_history="force", encoder="torch.nn.GRU")
    with pytest.raises(ValueError, match=r"the gru encoder reads long_history \['force'\], not 'joint_state'"):
        MemoryConfig(name="x", long_history="joint_state", encoder="gru")
    with pytest.raises(ValueError, match="needs memory.vae_checkpoint"):
        MemoryConfig(name="x", long_history="force", encoder="vae")


def test_kinds_declare_their_fields_and_online_needs():
    vae = memory_kind(MemoryConfig(name="s", long_history="joint_state", encoder="vae", vae_checkpoint="x.ckpt"))
    assert vae.item_fields() == {"state_history"} and vae.uses_vae_checkpoint
    oracle = memory_kind(MemoryConfig(name="o", long_history="events", encoder="count"))
    assert oracle.item_fields() == set() and oracle.obs_keys == ("events_so_far",)
    assert memory_kind(MemoryConfig()) is None
    assert not kind_class("gru").uses_vae_checkpoint
