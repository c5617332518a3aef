"""LightningDataModule of Stage 1: long wrench (or joint-state) histories pooled over task files.

Train/valid come from each file's mask/train and mask/valid; the normaliser is fitted on the training
split only and travels with the checkpoint (one pooled over all tasks as the paper, or, with
`normalize_per_task`, one per task as well). Training draws `steps_per_epoch * batch_size` items per
epoch with inverse-frequency task weights (random cut + noise pre-pad each draw); validation is a
fixed set of deterministic cuts with no pre-pad.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import lightning as L
import numpy as np
from torch.utils.data import DataLoader

from fmvla.data.history_dataset import (
    History,
    HistoryDataset,
    LengthGroupedBatches,
    check_length_grouping,
    fit_normalizer,
    fit_task_normalizers,
    load_histories,
    normalizer_for,
    pad_collate,
    task_balanced_sampler,
)
from fmvla.data.wrench_pipeline import HistoryPipeline, QuantileNormalizer
from fmvla.tasks.registry import MEMORY_EVENT


def dataset_files(data_dir: str | Path, tasks, files=None) -> list[Path]:
    """Explicit `files`, else <data_dir>/<task>.hdf5 per task; a missing file says how to make it."""
    paths = [Path(p) for p in files] if files else [Path(data_dir) / f"{t}.hdf5" for t in tasks]
    if not paths:
        raise ValueError("data: give `tasks` (files <data_dir>/<task>.hdf5) or `files`")
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"data: dataset file {p} does not exist; make it with "
                                    f"`python generate.py task={p.stem} out={p}`")
    return paths


def memory_event_frames(demo: h5py.Group, task: str, rate: float) -> np.ndarray:
    """Frame indices (at `rate`) of a stored demo's memory events (clicks, rounds, lifts); none if unrecorded."""
    event = MEMORY_EVENT.get(task)  # a task fmvla does not simulate (robot data) has none
    times = demo.get(f"event_times/{event}") if event else None
    return np.round(np.asarray(times[()] if times is not None else []) * rate).astype(int)


@dataclass
class PlotExample:
    """A whole held-out episode for reconstruction plots: normalised frames + memory-event frames."""

    label: str
    frames: np.ndarray  # (T, C) normalised
    event_frames: np.ndarray  # frame indices of the task's memory events


class HistoryDataModule(L.LightningDataModule):
    def __init__(self, *, data_dir: str = "data", tasks=("buttons", "wipe", "cups"), files=None,
                 stream: str = "wrench", arm: str = "right", rate: float = 30.0, ema_alpha: float = 0.3,
                 batch_size: int = 512, val_batch_size: int | None = None, steps_per_epoch: int = 1000,
                 num_workers: int = 0, whole_prob: float = 0.2, prepad_max: int = 1000,
                 prepad_sigma: float = 0.05, length_grouping: int = 0, normalize_per_task: bool = False,
                 soft_clip: float | None = None, seed: int = 0):
        super().__init__()
        self.paths = dataset_files(data_dir, tasks, files)
        self.stream, self.arm, self.rate, self.ema_alpha = stream, arm, float(rate), float(ema_alpha)
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size or min(batch_size, 64))
        self.steps_per_epoch, self.num_workers, self.seed = int(steps_per_epoch), int(num_workers), int(seed)
        self.length_grouping = check_length_grouping(length_grouping)  # batches per sorted pool; 0: off (the paper)
        self.item_kwargs = dict(whole_prob=whole_prob, prepad_max=int(prepad_max), prepad_sigma=float(prepad_sigma))
        self.normalize_per_task = bool(normalize_per_task)
        self.soft_clip = None if soft_clip is None else float(soft_clip)  # QuantileNormalizer.soft_clip
        self.normalizer: QuantileNormalizer | None = None  # pooled over every task (the paper's)
        self.task_normalizers: dict[str, QuantileNormalizer] | None = None  # normalize_per_task only
        self.train_histories: list[History] = []
        self.valid_histories: list[History] = []
        self._event_examples: list[PlotExample] | None = None

    # ----------------------------------------------------------------- setup
    def setup(self, stage: str | None = None) -> None:
        if self.normalizer is not None:
            return
        load = dict(stream=self.stream, arm=self.arm, rate=self.rate, ema_alpha=self.ema_alpha)
        self.train_histories = load_histories(self.paths, split="train", **load)
        self.valid_histories = load_histories(self.paths, split="valid", **load)
        self.normalizer = fit_normalizer(self.train_histories, self.soft_clip)
        if self.normalize_per_task:
            self.task_normalizers = fit_task_normalizers(self.train_histories, self.soft_clip)

    @property
    def channels(self) -> int:
        self.setup()
        return int(self.train_histories[0].frames.shape[1])

    def pipeline(self) -> dict:
        """Everything needed to turn a raw stream into the encoder's input: saved in the checkpoint."""
        self.setup()
        with h5py.File(self.paths[0], "r") as f:  # the raw stream's rate (100 Hz wrench, 20 Hz joint state)
            in_rate = float(f["data"].attrs["wrench_freq" if self.stream == "wrench" else "control_freq"])
        pipeline = HistoryPipeline(
            stream=self.stream, arm=self.arm, in_rate=in_rate, rate=self.rate, ema_alpha=self.ema_alpha,
            channels=self.channels, normalizer=self.normalizer.state_dict(),
            task_normalizers=({t: n.state_dict() for t, n in self.task_normalizers.items()}
                              if self.task_normalizers else None),
            # the training pre-pad: a frozen encoder's Stage-2 histories must be padded the same way
            prepad_max_frames=self.item_kwargs["prepad_max"], prepad_sigma=self.item_kwargs["prepad_sigma"],
            tasks=tuple(sorted({h.task for h in self.train_histories})), files=tuple(str(p) for p in self.paths))
        return pipeline.to_dict()

    def model_kwargs(self) -> dict:
        """What the model must carry in its checkpoint (see fmvla.training)."""
        return {"pipeline": self.pipeline()}

    # ----------------------------------------------------------------- loaders
    def train_dataloader(self) -> DataLoader:
        ds = HistoryDataset(self.train_histories, self.normalizer, train=True, seed=self.seed,
                            task_normalizers=self.task_normalizers, **self.item_kwargs)
        sampler = task_balanced_sampler(self.train_histories, self.steps_per_epoch * self.batch_size, self.seed)
        if self.length_grouping:
            batches = LengthGroupedBatches(ds, sampler, self.batch_size, self.length_grouping, self.seed)
            return DataLoader(batches, batch_size=None, num_workers=self.num_workers,
                              persistent_workers=self.num_workers > 0)
        return DataLoader(ds, batch_size=self.batch_size, sampler=sampler, collate_fn=pad_collate,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader:
        ds = HistoryDataset(self.valid_histories, self.normalizer, train=False, seed=self.seed,
                            task_normalizers=self.task_normalizers, **self.item_kwargs)
        return DataLoader(ds, batch_size=self.val_batch_size, shuffle=False, collate_fn=pad_collate,
                          num_workers=self.num_workers)

    # ----------------------------------------------------------------- plots
    def event_examples(self, limit: int = 64) -> list[PlotExample]:
        """Up to `limit` held-out episodes, whole and normalised, with their memory-event frames (read once;
        every validation epoch scores and plots the same episodes)."""
        self.setup()
        if self._event_examples is None:
            self._event_examples = []
            by_path: dict[str, list[History]] = {}
            for h in self.valid_histories[:limit]:
                by_path.setdefault(str(h.path), []).append(h)
            for path, histories in by_path.items():
                with h5py.File(path, "r") as f:
                    task = str(f["data"].attrs["task"])
                    for h in histories:
                        frames = memory_event_frames(f["data"][h.demo], task, self.rate)
                        norm = normalizer_for(h.task, self.normalizer, self.task_normalizers)
                        self._event_examples.append(PlotExample(f"{task} {h.demo}", norm.normalize(h.frames), frames))
        return self._event_examples

    def plot_examples(self, per_task: int = 3) -> list[PlotExample]:
        """Up to `per_task` held-out episodes per task, with different numbers of events where there are
        (one episode alone can be the one whose contacts are the hardest to draw)."""
        chosen: dict[str, list[PlotExample]] = {}
        counts: dict[str, set[int]] = {}
        examples = self.event_examples()
        for distinct in (True, False):
            for ex in examples:
                task, n = ex.label.split(" ")[0], len(ex.event_frames)
                picked = chosen.setdefault(task, [])
                fresh = all(ex is not other for other in picked)  # identity: examples hold arrays
                if len(picked) < per_task and fresh and not (distinct and n in counts.setdefault(task, set())):
                    picked.append(ex)
                    counts[task].add(n)
        return [ex for picked in chosen.values() for ex in picked]
