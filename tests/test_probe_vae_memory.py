"""The memory probe of experiments/probe_vae_memory.py runs on a real checkpoint and real episodes."""

from __future__ import annotations

import sys

from fmvla.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import probe_vae_memory  # noqa: E402


def test_probe_reports_every_baseline_per_task(tiny_vae_checkpoints, tiny_dataset):
    results = probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[str(tiny_dataset[0])], split="train",
                                   stride_s=1.0)
    row = results["tasks"]["buttons"]
    assert row["episodes"] >= 2  # the train split of the 3-demo file
    assert row["samples"] > 20
    for key in ("force_vae", "length", "force_vae+length", "random_encoder", "majority"):
        assert 0.0 <= row[key] <= 1.0
    assert row["contacts_drawn"] <= 1.0  # an untrained decoder can explain less than nothing (negative)
    table = probe_vae_memory.format_table(results)
    assert table.count("\n") == 2 and "| buttons |" in table


def test_probe_reads_a_state_vae_from_its_joint_state_stream(tiny_vae_checkpoints, tiny_dataset):
    """The State-VAE probe measures how much of the count the joint history carries (it used to refuse)."""
    results = probe_vae_memory.run(tiny_vae_checkpoints["state"], files=[str(tiny_dataset[0])], split="train",
                                   stride_s=1.0)
    force = probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[str(tiny_dataset[0])], split="train",
                                 stride_s=1.0)
    row = results["tasks"]["buttons"]
    assert row["samples"] == force["tasks"]["buttons"]["samples"]  # the same cuts of the same episodes
    assert 0.0 <= row["force_vae"] <= 1.0 and 0.0 <= row["length"] <= 1.0
