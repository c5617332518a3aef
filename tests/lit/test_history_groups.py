"""data.items_per_history: training batches of several windows of one demo under one shared pre-pad, so the
GRU memory runs once per history; the batches' structure, the shared prefixes, a real run, and refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_vla_stage2 import stage2_config

from fmvla.lit.vla_datamodule import VLADataModule
from fmvla.training import run_training

GRU_MEMORY = {"name": "fm_gru", "encoder": "gru", "long_history": "force", "state_window": True}


def _datamodule(data, per_history, memory=GRU_MEMORY, batch_size=8):
    return VLADataModule(memory=memory, obs="lowdim", cameras=(), files=[str(data)], num_workers=0,
                         batch_size=batch_size, steps_per_epoch=6, prepad_max_frames=30,
                         items_per_history=per_history, task="buttons")


def test_a_group_is_one_demo_under_one_pre_pad_and_its_histories_are_prefixes(tiny_dataset):
    dm = _datamodule(tiny_dataset[0], per_history=4)
    dm.setup()
    loader = dm.train_dataloader()
    assert len(loader) == 6
    seen_groups, prepads = set(), set()
    for batch in loader:
        groups = batch["history_group"]
        assert groups.shape == (8,) and len(set(groups.tolist())) == 2
        assert not seen_groups & set(groups.tolist())  # a group id (and so its pre-pad draw) is never reused
        seen_groups |= set(groups.tolist())
        frames, mask = batch["force_history"], batch["force_history_mask"]
        for g in groups.unique():
            members = torch.nonzero(groups == g)[:, 0]
            assert len({batch["demo"][i] for i in members}) == 1 and len(members) == 4
            lengths = mask[members].sum(1)
            longest = members[lengths.argmax()]
            for i, n in zip(members, lengths):
                torch.testing.assert_close(frames[i, :n], frames[longest, :n], atol=0, rtol=0)
            # the pre-pad's length: the history's frames beyond what the demo holds at the window's step
            demo = next(d for d in dm.train_set.demos if d.name == batch["demo"][int(members[0])])
            stream, counts = dm.train_set._history_source(demo, "force_history")
            prepads |= {int(n) - int(counts[int(batch["t"][i])]) for i, n in zip(members, lengths)}
            assert len({int(n) - int(counts[int(batch["t"][i])]) for i, n in zip(members, lengths)}) == 1
    assert len(prepads) > 1  # groups draw their own pre-pads


def test_a_gru_run_trains_on_history_groups_and_the_group_pass_equals_each_item_alone(tiny_dataset,
                                                                                      tiny_vae_checkpoints, tmp_path):
    cfg = stage2_config("fm_gru", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "data.batch_size=4",
                        "data.items_per_history=2", "trainer.max_steps=3", "data.steps_per_epoch=3")
    result = run_training(cfg)
    assert result["global_step"] == 3 and np.isfinite(result["metrics"]["valid/loss"])

    from fmvla.policy.runtime import load_policy

    policy = load_policy(result["last_checkpoint"])
    dm = _datamodule(tiny_dataset[0], per_history=4, batch_size=4)
    dm.setup()
    batch = next(iter(dm.train_dataloader()))
    memory = policy.model.memory
    with torch.no_grad():
        grouped = memory.features(batch)
        alone = memory.features({k: v for k, v in batch.items() if k != "history_group"})
    torch.testing.assert_close(grouped, alone, atol=1e-5, rtol=1e-5)


def test_history_groups_need_a_memory_that_shares_them_and_a_batch_they_divide(tiny_dataset):
    vae_memory = {"name": "fm_vla", "encoder": "vae", "long_history": "force", "state_window": True,
                  "vae_checkpoint": "unused.ckpt"}
    with pytest.raises(ValueError, match=r"items_per_history=2: memory fm_vla \(encoder=vae\).*\['gru'\]"):
        _datamodule(tiny_dataset[0], per_history=2, memory=vae_memory)
    with pytest.raises(ValueError, match=r"items_per_history=3 must be >= 1 and divide data.batch_size=8"):
        _datamodule(tiny_dataset[0], per_history=3)
    with pytest.raises(ValueError, match=r"items_per_history=0"):
        _datamodule(tiny_dataset[0], per_history=0)
    dm = _datamodule(tiny_dataset[0], per_history=2)
    dm.setup()
    with pytest.raises(ValueError, match="not a training one"):
        dm.valid_set[(0, 1)]
