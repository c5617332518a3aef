"""The memory probe of experiments/probe_vae_memory.py runs on a real checkpoint and real episodes."""

from __future__ import annotations

import sys

import numpy as np

from fmvla.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import probe_vae_memory  # noqa: E402


def test_probe_reports_every_baseline_per_task(tiny_vae_checkpoints, tiny_dataset):
    results = probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[str(tiny_dataset[0])], split="train",
                                   stride_s=1.0, folds=2, repeats=3)
    row = results["tasks"]["buttons"]
    assert row["episodes"] >= 2  # the train split of the 3-demo file
    for name in ("force_vae", "length", "random_encoder"):  # the mean over the splits, each split's accuracy kept
        assert len(row["per_repeat"][name]) == 3 and abs(np.mean(row["per_repeat"][name]) - row[name]) < 1e-12
    d = row["vs_length"]["force_vae"]  # paired: the same splits for both
    diffs = np.subtract(row["per_repeat"]["force_vae"], row["per_repeat"]["length"])
    assert abs(d["mean"] - diffs.mean()) < 1e-12 and d["ahead"] == int((diffs > 0).sum()) and d["repeats"] == 3
    assert row["vs_random"]["repeats"] == 3
    assert row["samples"] > 20
    for key in ("force_vae", "length", "force_vae+length", "random_encoder", "majority"):
        assert 0.0 <= row[key] <= 1.0
    assert row["contacts_drawn"] <= 1.0  # an untrained decoder can explain less than nothing (negative)
    labels = probe_vae_memory.probe_samples(probe_vae_memory.load_history_encoder(tiny_vae_checkpoints["force"]),
                                            [str(tiny_dataset[0])], "train", 1.0)[1]
    for name in ("force_vae", "length", "force_vae+length"):
        per_count = row["per_count"][name]
        assert sorted(per_count) == sorted(set(labels.tolist()))
        # the per-count shares, weighted by each count's cuts, are the overall accuracy
        weighted = sum(per_count[c] * (labels == c).sum() for c in per_count) / len(labels)
        assert abs(weighted - row[name]) < 1e-9
    table = probe_vae_memory.format_table(results)
    assert "| buttons |" in table and "buttons: right per true count so far" in table
    assert table.count("| force_vae |") == 1 and table.count("| length |") == 1
    assert "2-fold probe over episodes, mean of 3 splits" in table


def test_probe_reads_a_state_vae_from_its_joint_state_stream(tiny_vae_checkpoints, tiny_dataset):
    """The State-VAE probe measures how much of the count the joint history carries (it used to refuse)."""
    results = probe_vae_memory.run(tiny_vae_checkpoints["state"], files=[str(tiny_dataset[0])], split="train",
                                   stride_s=1.0, folds=2, repeats=1)
    force = probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[str(tiny_dataset[0])], split="train",
                                 stride_s=1.0, folds=2, repeats=1)
    row = results["tasks"]["buttons"]
    assert row["samples"] == force["tasks"]["buttons"]["samples"]  # the same cuts of the same episodes
    assert 0.0 <= row["force_vae"] <= 1.0 and 0.0 <= row["length"] <= 1.0
