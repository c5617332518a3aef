"""experiments/memory_reliance.py on a real (tiny) FM-VLA run: paired losses, and the swap reaches the policy."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from test_vla_stage2 import stage2_config

from fmvla.paths import REPO_ROOT
from fmvla.training import run_training

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import memory_reliance  # noqa: E402


def test_a_window_is_counted_by_its_tasks_memory_event():
    events = {"grasp": torch.tensor(0), "lift": torch.tensor(2), "return": torch.tensor(0)}  # h5py's order
    assert memory_reliance.item_count({"task": "cups", "events_so_far": events}) == 2  # lifts, not grasps
    assert memory_reliance.item_count({"task": "wipe", "events_so_far": {"round": torch.tensor(1),
                                                                          "stroke": torch.tensor(5)}}) == 1
    with pytest.raises(ValueError, match="'click'"):
        memory_reliance.item_count({"task": "buttons", "events_so_far": {}})


def test_swapping_the_memory_changes_nothing_through_a_zero_projector_and_something_through_a_trained_one(
        tiny_dataset, tiny_vae_checkpoints, tmp_path):
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.max_steps=3",
                        "data.steps_per_epoch=3", "model.warmup_steps=1")
    ckpt = run_training(cfg)["last_checkpoint"]
    trained = memory_reliance.measure(cfg.data, ckpt, items=12, repeats=2)
    assert trained and {r["count"] for r in trained} >= {0, 1}  # windows before and after a click
    assert all(np.isfinite(r["own"]) and np.isfinite(r["swapped"]) for r in trained)
    assert any(abs(r["swapped"] - r["own"]) > 1e-7 for r in trained)  # a trained projector passes the memory on
    assert all(r["partner_count"] != r["count"] for r in trained)
    on_train = memory_reliance.measure(cfg.data, ckpt, items=12, repeats=2, split="train")
    assert on_train and [r["own"] for r in on_train] != [r["own"] for r in trained]  # other windows: other losses
    same = memory_reliance.measure(cfg.data, ckpt, items=12, repeats=2, split="train", partner="same_count")
    assert same and all(r["partner_count"] == r["count"] and r["partner_demo"] != r["demo"] for r in same)
    own = {r["window"]: r["own"] for r in on_train}  # the same window and draws: the same own-memory loss
    assert all(r["own"] == own[r["window"]] for r in same)
    window = memory_reliance.measure(cfg.data, ckpt, items=12, repeats=2, swap="state_window")
    assert [r["own"] for r in window] == [r["own"] for r in trained]  # the same windows and draws ...
    assert [r["swapped"] for r in window] != [r["swapped"] for r in trained]  # ... another input swapped

    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    for key in ("policy.memory.proj.weight", "policy.memory.proj.bias"):
        state["state_dict"][key].zero_()  # the zero-init projector of an untrained run: the memory cannot matter
    zeroed = tmp_path / "zero_projector.ckpt"
    torch.save(state, zeroed)
    rows = memory_reliance.measure(cfg.data, zeroed, items=12, repeats=2)
    assert [r["own"] for r in rows] == [r["swapped"] for r in rows]  # paired draws: exactly equal
    table = memory_reliance.summarise(rows)
    assert "| all | " in table and table.count("\n") >= 3 and "+0.0000 +- 0.0000" in table


def test_a_run_on_cached_latents_is_measured_too(tiny_dataset, tiny_vae_checkpoints, tmp_path):
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.max_steps=3",
                        "data.steps_per_epoch=3", "model.warmup_steps=1", "data.memory_cache_draws=2")
    ckpt = run_training(cfg)["last_checkpoint"]
    for partner in memory_reliance.PARTNERS:
        rows = memory_reliance.measure(cfg.data, ckpt, items=12, repeats=1, split="train", partner=partner)
        assert rows and all(np.isfinite(r["swapped"]) for r in rows)
