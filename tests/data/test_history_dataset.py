"""Stage-1 history data from a real generated dataset: processing, normalisation, pre-pad, errors."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from fmvla.data import store
from fmvla.data.history_dataset import (
    HistoryDataset,
    fit_normalizer,
    inverse_frequency_weights,
    load_histories,
    pad_collate,
)


def test_histories_are_30hz_and_normalised_items_prepad_only_in_training(tiny_dataset):
    path, _ = tiny_dataset
    train = load_histories([path], split="train")
    ep = store.read_episode(path, train[0].demo, load_images=False)
    assert abs(len(train[0].frames) - ep.num_wrench_samples * 0.3) <= 1  # 100 Hz -> 30 Hz
    norm = fit_normalizer(train)
    ds_train = HistoryDataset(train, norm, train=True, whole_prob=1.0, prepad_max=50, seed=0)
    ds_eval = HistoryDataset(train, norm, train=False, whole_prob=1.0, prepad_max=50)
    n = len(train[0].frames)
    lengths = {len(ds_train[0]) for _ in range(20)}
    assert min(lengths) >= n and max(lengths) > n  # random noise prefixes
    assert len(ds_eval[0]) == n  # never at evaluation
    np.testing.assert_allclose(ds_eval[0].numpy(), norm.normalize(train[0].frames), atol=1e-6)


def test_collate_masks_padding_and_sampler_balances_tasks(tiny_dataset):
    path, _ = tiny_dataset
    hist = load_histories([path], split="train")
    ds = HistoryDataset(hist, fit_normalizer(hist), train=False, whole_prob=0.0)
    frames, mask = pad_collate([ds[i] for i in range(len(ds))])
    assert frames.shape[0] == len(ds) and mask.dtype == torch.bool
    assert (frames[~mask] == 0).all() and mask.sum() == sum(len(ds[i]) for i in range(len(ds)))
    hist[0].task = "other"  # two tasks of unequal size get equal total weight
    w = inverse_frequency_weights(hist)
    assert w[0] == pytest.approx(sum(w[1:]))


def test_nan_wrench_and_missing_stream_name_demo_and_index(tiny_dataset, tmp_path):
    path, _ = tiny_dataset
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(Path(path).read_bytes())
    with h5py.File(bad, "r+") as f:
        demo = f["mask/train"][0].decode()
        f["data"][demo]["obs/joint_state"][5, 0] = np.nan  # joint_state is not checked by the store
    with pytest.raises(store.DatasetError, match=re.escape(f"bad.hdf5: {demo} 'obs/joint_state' has NaN/inf at sample 5")):
        load_histories([bad], stream="joint_state")
    with pytest.raises(ValueError, match="stream"):
        load_histories([path], stream="torque")


def _items(batches):
    return sorted((int(m.sum()), round(float(x[m].sum()), 4)) for frames, mask in batches for x, m in zip(frames, mask))


def test_length_grouped_batches_regroup_the_same_items_with_less_padding(tiny_dataset):
    from torch.utils.data import DataLoader

    from fmvla.data.history_dataset import LengthGroupedBatches, task_balanced_sampler

    path, _ = tiny_dataset
    hist = load_histories([path], split="train")
    norm = fit_normalizer(hist)
    batch, draws = 4, 4 * 7 + 2  # a last, short batch too

    def dataset():  # identical random cuts and pre-pads when the items are built in the same order
        return HistoryDataset(hist, norm, train=True, prepad_max=200, seed=3)

    sampler = list(task_balanced_sampler(hist, draws, seed=1))  # one draw of indices for both loaders
    plain = list(DataLoader(dataset(), batch_size=batch, sampler=sampler, collate_fn=pad_collate))
    grouped = list(LengthGroupedBatches(dataset(), sampler, batch, pool_batches=4, seed=1))
    assert len(grouped) == len(plain) == -(-draws // batch) == len(LengthGroupedBatches(dataset(), sampler, batch, 4))
    assert _items(grouped) == _items(plain)  # the same histories, only regrouped

    def padded(batches):
        return sum(int((~m).sum()) for _, m in batches) / sum(m.numel() for _, m in batches)

    assert padded(grouped) < padded(plain)
    for _, mask in grouped:  # within a batch the items come from one length-sorted run of the pool
        lengths = mask.sum(dim=1)
        assert (lengths[1:] >= lengths[:-1]).all()

    # two loader workers split the pools: every draw is produced once
    workers = DataLoader(LengthGroupedBatches(dataset(), sampler, batch, 4, seed=1), batch_size=None, num_workers=2,
                         persistent_workers=True)
    assert sum(len(m) for _, m in workers) == draws
    with pytest.raises(ValueError, match="length_grouping"):
        LengthGroupedBatches(dataset(), sampler, batch, pool_batches=1)


def test_datamodule_rejects_a_length_grouping_of_one(tiny_dataset):
    from fmvla.lit.history_datamodule import HistoryDataModule

    path, _ = tiny_dataset
    with pytest.raises(ValueError, match="data.length_grouping"):
        HistoryDataModule(files=[str(path)], tasks=["buttons"], length_grouping=1)


def test_ungrouped_loader_workers_draw_different_cuts_and_prepads(tiny_dataset):
    from torch.utils.data import DataLoader

    path, _ = tiny_dataset
    hist = load_histories([path], split="train")[:1]  # one history: any difference comes from the draws
    ds = HistoryDataset(hist, fit_normalizer(hist), train=True, prepad_max=200, seed=3)
    loader = DataLoader(ds, batch_size=1, sampler=[0] * 16, collate_fn=pad_collate, num_workers=2)
    lengths = [int(mask.sum()) for _, mask in loader]
    # batches alternate between the two workers; copies of one random stream would repeat each other
    assert lengths[0::2] != lengths[1::2]
