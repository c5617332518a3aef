"""Stage-1 data: long wrench (or joint-state) histories from every task file, as the Force-VAE sees them.

Each demo's stream is processed once at load (causal resample to 30 Hz, causal EMA); the training
split's q01/q99 fix the normaliser. An item is the history from the episode start to a random cut
point (or the whole episode), normalised, and in training pre-padded with a random-length noise
prefix, so the history length does not reveal how far the episode got. Task files are sampled with
inverse-frequency weights so a small task is not drowned by a large one.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, WeightedRandomSampler, get_worker_info

from fmvla.data import store
from fmvla.data.wrench_pipeline import QuantileNormalizer, noise_prepad, process_stream


@dataclass
class History:
    task: str
    demo: str
    frames: np.ndarray  # (T, C) float64 at `rate`, resampled + EMA, not yet normalised
    path: str = ""  # the file it came from


def read_stream(f: h5py.File, path: str, demo: str, stream: str, arm: str) -> tuple[np.ndarray, float]:
    g = f["data"][demo]
    if stream == "wrench":
        key = f"wrench/{arm}"
        rate = float(f["data"].attrs["wrench_freq"])
    elif stream == "joint_state":
        key = "obs/joint_state"
        rate = float(f["data"].attrs["control_freq"])
    else:
        raise ValueError(f"stream must be 'wrench' or 'joint_state', got {stream!r}")
    if key not in g:
        raise store.DatasetError(f"{path}: {demo} has no '{key}' (a dataset without {stream} cannot train this VAE)")
    x = g[key][()].astype(np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise store.DatasetError(f"{path}: {demo} '{key}' must be a non-empty (N, C) array, got {x.shape}")
    bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if bad.size:
        raise store.DatasetError(f"{path}: {demo} '{key}' has NaN/inf at sample {int(bad[0])}")
    return x, rate


def load_histories(paths, *, stream: str = "wrench", arm: str = "right", rate: float = 30.0,
                   ema_alpha: float = 0.3, split: str = "train") -> list[History]:
    """Every demo of the given split (mask/train or mask/valid) of every file, processed up to EMA."""
    out = []
    for path in paths:
        store.validate_dataset(path)  # clear errors for missing/corrupt files and keys first
        with h5py.File(path, "r") as f:
            task = str(f["data"].attrs["task"])
            demos = [d.decode() for d in f[f"mask/{split}"][()]]
            for demo in demos:
                x, in_rate = read_stream(f, str(path), demo, stream, arm)
                out.append(History(task, demo, process_stream(x, in_rate, rate, ema_alpha), str(path)))
    if not out:
        raise ValueError(f"no '{split}' demos in {list(map(str, paths))}")
    return out


def fit_normalizer(histories: list[History], soft_clip: float | None = None) -> QuantileNormalizer:
    return QuantileNormalizer.fit(np.concatenate([h.frames for h in histories], axis=0), soft_clip=soft_clip)


def fit_task_normalizers(histories: list[History], soft_clip: float | None = None) -> dict[str, QuantileNormalizer]:
    """One normaliser per task, each fitted on that task's frames only.

    One pooled q01/q99 lets the task with the widest forces set every task's scale: with buttons, wipe
    and cups pooled, the cups' Fy and Mx shrink 9x and 16x (experiments/wrench_scale_by_task.py)."""
    by_task: dict[str, list[History]] = {}
    for h in histories:
        by_task.setdefault(h.task, []).append(h)
    return {task: fit_normalizer(hs, soft_clip) for task, hs in sorted(by_task.items())}


def normalizer_for(task: str | None, pooled: QuantileNormalizer, by_task: dict[str, QuantileNormalizer] | None,
                   what: str = "this normaliser") -> QuantileNormalizer:
    """`pooled`, or `task`'s own statistics when there are per-task ones (Stage 1's normalize_per_task)."""
    if not by_task:
        return pooled
    if task not in by_task:
        raise ValueError(f"{what} was trained with per-task normalisation on {sorted(by_task)}: "
                         f"it has no statistics for task {task!r}")
    return by_task[task]


def task_weights(tasks: list[str]) -> torch.Tensor:
    """Weight 1 / (items of its task) per item, so that every task is drawn equally often."""
    counts = Counter(tasks)
    return torch.tensor([1.0 / counts[t] for t in tasks], dtype=torch.double)


def inverse_frequency_weights(histories: list[History]) -> torch.Tensor:
    """Per-item sampling weights so that every task is drawn equally often."""
    return task_weights([h.task for h in histories])


def task_balanced_sampler(histories: list[History], num_samples: int, seed: int = 0) -> WeightedRandomSampler:
    return WeightedRandomSampler(inverse_frequency_weights(histories), num_samples, replacement=True,
                                 generator=torch.Generator().manual_seed(seed))


class HistoryDataset(Dataset):
    """Items: a normalised history prefix (L, C) float32; training adds the noise pre-pad."""

    def __init__(self, histories: list[History], normalizer: QuantileNormalizer, *, train: bool,
                 whole_prob: float = 0.2, prepad_max: int = 1000, prepad_sigma: float = 0.05, seed: int = 0,
                 task_normalizers: dict[str, QuantileNormalizer] | None = None):
        self.histories, self.normalizer, self.train = histories, normalizer, train
        self.task_normalizers = task_normalizers  # when given, each history uses its task's statistics
        missing = sorted({h.task for h in histories} - set(task_normalizers or {})) if task_normalizers else []
        if missing:
            raise ValueError(f"task_normalizers has no statistics for task(s) {missing}")
        self.whole_prob, self.prepad_max, self.prepad_sigma = whole_prob, prepad_max, prepad_sigma
        self.seed = seed
        self._epoch_rng = np.random.default_rng(seed)
        self._rng_worker: tuple[int, int] | None = None  # the loader worker the stream was seeded for

    def __len__(self) -> int:
        return len(self.histories)

    def _train_rng(self) -> np.random.Generator:
        # every loader worker holds a copy of this dataset and so of one random stream: reseed each copy
        # from torch's per-worker seed (new for each worker and each fresh set of workers), or the workers
        # would draw identical cut points and pre-pads. The main process keeps the stream of `seed`.
        worker = get_worker_info()
        key = None if worker is None else (worker.id, worker.seed)
        if key != self._rng_worker:
            self._rng_worker = key
            self._epoch_rng = np.random.default_rng(self.seed if worker is None else [self.seed, worker.seed])
        return self._epoch_rng

    def __getitem__(self, i: int) -> torch.Tensor:
        rng = self._train_rng() if self.train else np.random.default_rng([self.seed, i])
        frames = self.histories[i].frames
        cut = len(frames) if rng.random() < self.whole_prob else int(rng.integers(1, len(frames) + 1))
        x = normalizer_for(self.histories[i].task, self.normalizer, self.task_normalizers).normalize(frames[:cut])
        if self.train and self.prepad_max > 0:  # never at inference: the paper disables it there
            x = noise_prepad(x, rng, self.prepad_max, self.prepad_sigma)
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def pad_collate(items: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad to the longest item: frames (B, L, C) and mask (B, L), True on real frames."""
    longest = max(len(x) for x in items)
    frames = torch.zeros(len(items), longest, items[0].shape[1])
    mask = torch.zeros(len(items), longest, dtype=torch.bool)
    for b, x in enumerate(items):
        frames[b, : len(x)] = x
        mask[b, : len(x)] = True
    return frames, mask


def check_length_grouping(value) -> int:
    """`data.length_grouping` as an int: 0 (off) or the batches per length-sorted pool (>= 2: a pool of one
    batch would sort nothing)."""
    n = int(value)
    if n == 1 or n < 0:
        raise ValueError(f"data.length_grouping: 0 (off) or >= 2 batches per pool, got {value}")
    return n


class LengthGroupedBatches(IterableDataset):
    """Training batches of similar-length histories, so less of each batch is padding.

    Random cut points make item lengths spread from a few frames to a whole episode plus pre-pad; a batch
    padded to its longest item then spends about half of the encoder's per-frame work on padding. This
    draws `pool_batches` batches' worth of items (the sampler's indices, built as usual), sorts them by
    length, cuts them into batches and yields those in random order. The items are exactly the ones the
    ungrouped loader would draw; only which items share a batch changes. Use with DataLoader(batch_size=None);
    with several loader workers each takes every n-th pool, so no item is produced twice (keep the workers
    persistent: a fresh worker copy would restart the sampler's random stream every epoch).
    """

    def __init__(self, dataset: HistoryDataset, indices, batch_size: int, pool_batches: int, seed: int = 0):
        if not check_length_grouping(pool_batches):
            raise ValueError("data.length_grouping: 0 means no grouping; build the ordinary loader instead")
        self.dataset, self.indices = dataset, indices
        self.batch_size, self.pool_batches, self.seed = int(batch_size), int(pool_batches), int(seed)
        self._epoch = 0

    def __len__(self) -> int:
        return -(-len(self.indices) // self.batch_size)

    def __iter__(self):
        worker = get_worker_info()  # each worker's copy of the dataset draws its own stream (HistoryDataset)
        wid, nworkers = (worker.id, worker.num_workers) if worker is not None else (0, 1)
        rng = np.random.default_rng([self.seed, self._epoch, wid, 1])
        self._epoch += 1
        indices = list(self.indices)
        pool = self.pool_batches * self.batch_size
        for n, start in enumerate(range(0, len(indices), pool)):
            if n % nworkers != wid:
                continue
            items = sorted((self.dataset[i] for i in indices[start:start + pool]), key=len)
            batches = [items[j:j + self.batch_size] for j in range(0, len(items), self.batch_size)]
            for b in rng.permutation(len(batches)):
                yield pad_collate(batches[b])
