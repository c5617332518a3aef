"""experiments/memory_shift.py on a real (tiny) FM-VLA run: rollouts in real MuJoCo, their memory tokens
against the demonstrations'."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch
from test_vla_stage2 import stage2_config

from fmvla.paths import REPO_ROOT
from fmvla.training import run_training

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import memory_shift  # noqa: E402


def test_nearest_distance_is_zero_on_the_reference_and_exact_off_it():
    reference = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(memory_shift.nearest_distance(reference, reference), [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(memory_shift.nearest_distance(np.array([[3.0, 0.0], [6.0, 8.0]]), reference),
                               [3.0, 5.0])


def test_rollouts_record_one_memory_reading_per_replan(tiny_dataset, tiny_vae_checkpoints, tmp_path):
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.max_steps=3",
                        "data.steps_per_epoch=3", "model.warmup_steps=1", "evaluation.enabled=false")
    ckpt = run_training(cfg)["last_checkpoint"]
    result = memory_shift.measure(cfg, ckpt, trials=1, items=16, max_episode_s=1.0)
    assert result["held_out_median_nn"] > 0 and result["train_windows"] == 16
    execute = int(cfg.evaluation.execute_steps)
    targets = cfg.evaluation.trials or cfg.task.eval.trials
    assert sorted(r["target"] for r in result["records"]) == sorted(int(t) for t in targets)  # one per target
    for r in result["records"]:
        assert r["replans"] == math.ceil(r["steps"] / execute) == len(r["distances"])  # each re-plan read once
        assert min(r["distances"]) >= 0 and np.isfinite(r["ratio"]) and r["ratio"] > 0
        assert 0.0 <= r["beyond_p95"] <= 1.0
    assert "median over rollouts" in memory_shift.summarise(result)

    with pytest.raises(ValueError, match="seed"):  # trial seeds among the demos' would replay training layouts
        memory_shift.measure(cfg, ckpt, trials=1, items=16, seed_start=0, max_episode_s=1.0)
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    for key in ("policy.memory.proj.weight", "policy.memory.proj.bias"):
        state["state_dict"][key].zero_()  # every window's tokens alike: nothing to compare against
    zeroed = tmp_path / "zero_projector.ckpt"
    torch.save(state, zeroed)
    with pytest.raises(ValueError, match="zero projector"):
        memory_shift.measure(cfg, zeroed, trials=1, items=16, max_episode_s=1.0)
