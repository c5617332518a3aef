"""The memory probe of experiments/probe_vae_memory.py runs on a real checkpoint and real episodes."""

from __future__ import annotations

import sys

import numpy as np
import pytest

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


def test_probe_fitted_on_one_split_is_tested_on_the_other(tiny_vae_checkpoints, tiny_dataset):
    """--fit-split: one probe fitted on the training episodes, scored on the held-out ones, paired bootstraps."""
    path = str(tiny_dataset[0])
    results = probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[path], split="valid", stride_s=1.0,
                                   repeats=4, fit_split="train")
    enc = probe_vae_memory.load_history_encoder(tiny_vae_checkpoints["force"])
    _, test_labels, test_episodes, _ = probe_vae_memory.probe_samples(enc, [path], "valid", 1.0)
    _, _, fit_episodes, _ = probe_vae_memory.probe_samples(enc, [path], "train", 1.0)
    assert not set(test_episodes) & set(fit_episodes)
    row = results["tasks"]["buttons"]
    assert row["samples"] == len(test_labels) and row["fit_episodes"] == len(set(fit_episodes))
    for name in ("force_vae", "length", "force_vae+length", "random_encoder"):
        per_count = row["per_count"][name]  # the single probe's accuracy, split by count, weights its cuts
        weighted = sum(per_count[c] * (test_labels == c).sum() for c in per_count) / len(test_labels)
        assert abs(weighted - row[name]) < 1e-9
        assert len(row["per_repeat"][name]) == 4 and all(0.0 <= a <= 1.0 for a in row["per_repeat"][name])
    assert row["vs_length"]["force_vae"]["repeats"] == 4
    assert "probe fitted on the train episodes, tested on the valid ones" in probe_vae_memory.format_table(results)
    correct = np.array([True, False, True, True])  # episode a: 2 of 2 right, b: 1 of 2
    accs = probe_vae_memory.bootstrap_accuracies(correct, np.array(["a", "a", "b", "b"]), 50, 0)
    assert set(np.round(accs, 6)) <= {1.0, 0.75, 0.5} and len(set(accs)) > 1
    with pytest.raises(ValueError, match="both 'valid'"):
        probe_vae_memory.run(tiny_vae_checkpoints["force"], files=[path], split="valid", fit_split="valid")
