"""LightningDataModule of Stage 2: training windows for the policy, fields chosen by the memory config.

The memory variant decides what an item carries (force history, state history, state window, TA-VLA
wrench windows, pi-MEM visual history). A frozen VAE brings its own normaliser for the stream it
reads (the Stage-1 training split's statistics) and its training pre-pad, so the policy sees its memory
input exactly as the VAE was trained; every other statistic is fitted on this data's training split.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping

import lightning as L
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, Subset

from fmvla.data import store
from fmvla.data.vla_dataset import (
    LONG_HISTORY_NORMALIZERS,
    LONG_HISTORY_STREAMS,
    EventSampling,
    VLAWindowDataset,
    WindowConfig,
    check_items_per_history,
    fit_vla_normalizers,
    normalizers_state_dict,
    vla_collate,
)
from fmvla.data.wrench_pipeline import HistoryPipeline, QuantileNormalizer
from fmvla.lit.history_datamodule import dataset_files
from fmvla.lit.latent_cache import CachedLatentDataset
from fmvla.modules.history_encoder import load_history_encoder
from fmvla.policy.config import MemoryConfig
from fmvla.policy.memories import kind_class, memory_kind, registered
from fmvla.tasks.registry import env_setting_differences
from fmvla.utils import dataclass_from_dict

log = logging.getLogger(__name__)


def window_fields(memory: MemoryConfig) -> set[str]:
    """The dataset fields an item needs: what the memory kind reads, plus the features it switches on."""
    kind = memory_kind(memory)
    fields = kind.item_fields() if kind is not None else set()
    if memory.state_window:
        fields.add("state_window")
    if memory.force_window:
        fields.add("ta_vla")
    if memory.visual_frames > 1:
        fields.add("visual_history")
    return fields


def window_config(memory: MemoryConfig, *, obs: str, cameras, horizon: int, **overrides) -> WindowConfig:
    """The dataset's WindowConfig for a memory variant (the policy's time settings are the one source)."""
    return WindowConfig(fields=window_fields(memory), obs=obs, cams=tuple(cameras), action_horizon=horizon,
                        state_window_s=memory.state_window_s, state_taps=memory.state_taps,
                        wrench_window_s=memory.force_window_s, wrench_taps=memory.force_taps,
                        visual_history_frames=memory.visual_frames, visual_stride_s=memory.visual_stride_s,
                        **overrides)


def vae_window(window: WindowConfig, pipeline: HistoryPipeline, long_history: str, checkpoint) -> WindowConfig:
    """The window config whose histories are made as the frozen VAE's were: its frame rate, EMA, wrench
    arm and training pre-pad (Stage 1's recorded pipeline is the one source; a value configured for
    Stage 2 that differs is replaced, with a log line)."""
    stream = LONG_HISTORY_STREAMS[long_history]
    if pipeline.stream != stream:
        raise ValueError(f"memory.vae_checkpoint {checkpoint}: a VAE over the {pipeline.stream} stream, but "
                         f"memory.long_history={long_history} needs one over {stream}")
    derived = {"history_rate": float(pipeline.rate), "ema_alpha": float(pipeline.ema_alpha)}
    if stream == "wrench":
        derived["arms"] = (pipeline.arm,)
    changed = {k: (getattr(window, k), v) for k, v in derived.items() if getattr(window, k) != v}
    if changed:
        log.info("data: histories as the VAE %s was trained: %s", checkpoint,
                 ", ".join(f"{k} {v} (configured {old})" for k, (old, v) in changed.items()))
    return vae_prepad(dataclasses.replace(window, **derived), pipeline, checkpoint)


def vae_prepad(window: WindowConfig, pipeline: Mapping, checkpoint) -> WindowConfig:
    """The window config with the frozen VAE's own training pre-pad. Its latent moves with the padding
    (positions are absolute frame indices), so Stage-2 histories padded longer than Stage 1 ever padded
    would feed the policy latents the encoder never produced in training. Checkpoints written before the
    pipeline recorded it keep the configured pre-pad."""
    if pipeline.get("prepad_max_frames") is None:
        return window
    vae_max, vae_sigma = int(pipeline["prepad_max_frames"]), float(pipeline["prepad_sigma"])
    if (vae_max, vae_sigma) != (window.prepad_max_frames, window.prepad_sigma):
        log.info("data: pre-pad of up to %d frames (sigma %.3g) from %s, in place of the configured %d (%.3g)",
                 vae_max, vae_sigma, checkpoint, window.prepad_max_frames, window.prepad_sigma)
    return dataclasses.replace(window, prepad_max_frames=vae_max, prepad_sigma=vae_sigma)


class VLADataModule(L.LightningDataModule):
    def __init__(self, *, memory: dict, obs: str = "rgb", cameras=("head", "right_wrist", "left_wrist"),
                 horizon: int = 30, data_dir: str = "data", tasks=("buttons",), files=None,
                 batch_size: int = 32, val_batch_size: int | None = None, steps_per_epoch: int = 1000,
                 val_items: int = 256, num_workers: int = 0, seed: int = 0, prepad_max_frames: int = 1000,
                 prepad_sigma: float = 0.05, lowdim_hand_relative: bool = False, lowdim_near_mm=None,
                 lowdim_rotation: str = "quat",
                 rot6d_scale: str = "unit", task: str | None = None,
                 action_repr: str = "delta", dual_hold_mm: float = 5.0, memory_cache_draws: int = 0,
                 items_per_history: int = 1, instruction_swap: float = 0.0,
                 near_event_weight: float = 1.0, near_event_window_s=(1.5, 3.0), task_env=None):
        super().__init__()
        self.paths = dataset_files(data_dir, tasks, files)
        if task is not None:  # the run's `task` also picks the env its evaluation builds: they must agree
            for path in self.paths:
                held = store.file_task(path)
                if held != task:
                    raise ValueError(f"data: {path} holds task '{held}' but the run's task={task} (whose env "
                                     f"settings the evaluation uses); pass task={held}, or data of task {task}")
        self.memory = dataclass_from_dict(MemoryConfig, memory, "memory")
        if task_env is not None and task is not None:  # task_env is that one task's
            self._check_env_settings(task, task_env, images=obs == "rgb")
        self.window = window_config(self.memory, obs=obs, cameras=cameras, horizon=int(horizon),
                                    prepad_max_frames=int(prepad_max_frames), prepad_sigma=float(prepad_sigma),
                                    lowdim_hand_relative=bool(lowdim_hand_relative), lowdim_near_mm=lowdim_near_mm,
                                    lowdim_rotation=str(lowdim_rotation),
                                    rot6d_scale=str(rot6d_scale), action_repr=str(action_repr),
                                    dual_hold_mm=float(dual_hold_mm), instruction_swap=float(instruction_swap))
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size or batch_size)
        self.steps_per_epoch, self.val_items = int(steps_per_epoch), int(val_items)
        self.num_workers, self.seed = int(num_workers), int(seed)
        self.memory_cache_draws = int(memory_cache_draws)
        if len(near_event_window_s) != 2:
            raise ValueError(f"data.near_event_window_s must be [seconds before, seconds after] an event, "
                             f"got {list(near_event_window_s)}")
        self.near_event = EventSampling(float(near_event_weight), *(float(s) for s in near_event_window_s))
        kind = memory_kind(self.memory)
        if self.memory_cache_draws and not (kind is not None and kind.uses_vae_checkpoint):
            raise ValueError(f"data.memory_cache_draws={self.memory_cache_draws}: only a frozen VAE's latents can be "
                             f"cached (memory=fm_vae, force_only, state_only); memory {self.memory.name} has "
                             f"encoder={self.memory.encoder}, which trains with the policy: set it to 0")
        self.items_per_history = int(items_per_history)
        check_items_per_history(self.items_per_history, self.batch_size)
        if self.items_per_history > 1 and not (kind is not None and kind.shares_history_prefixes):
            sharing = [name for name in registered() if kind_class(name).shares_history_prefixes]
            raise ValueError(f"data.items_per_history={self.items_per_history}: memory {self.memory.name} "
                             f"(encoder={self.memory.encoder}) reads each item's history on its own; only the "
                             f"encoders {sharing} serve prefixes of one history with one pass: set it to 1")
        self.normalizers: dict[str, QuantileNormalizer] | None = None
        self.train_set = self.valid_set = None

    def _check_env_settings(self, task: str, task_env, images: bool) -> None:
        """The evaluation builds its env from the run's task.env: the demos must come from that env."""
        if isinstance(task_env, DictConfig):
            task_env = OmegaConf.to_container(task_env, resolve=True)
        for path in self.paths:
            recorded = store.file_env_kwargs(path)
            if not recorded:  # imported data that kept no env settings: nothing to compare
                continue
            differences = env_setting_differences(task, recorded, dict(task_env), images=images)  # every file holds `task`
            if differences:
                listed = "; ".join(f"task.env.{k}: data {a!r}, run {b!r}" for k, (a, b) in differences.items())
                fix = " ".join(f"task.env.{k}={json.dumps(a).replace(' ', '')}" for k, (a, _) in differences.items())
                raise ValueError(f"data: {path} was recorded in another env than the run's task config, which the "
                                 f"evaluation builds ({listed}); train with the data's settings ({fix}), or "
                                 f"regenerate the data (data.task_env=null skips this check)")

    def setup(self, stage: str | None = None) -> None:
        if self.normalizers is not None:
            return
        kind, vae = memory_kind(self.memory), None
        if kind is not None and kind.uses_vae_checkpoint:  # histories made and normalised as the VAE's were
            vae = load_history_encoder(self.memory.vae_checkpoint)
            self.window = vae_window(self.window, vae.pipeline, self.memory.long_history, self.memory.vae_checkpoint)
        norms = fit_vla_normalizers(self.paths, self.window)
        if vae is not None:  # the frozen VAE's own statistics for the stream it reads
            key = LONG_HISTORY_NORMALIZERS[self.memory.long_history]
            norms[key] = vae.normalizer_for(self._single_task()) if vae.task_normalizers else vae.normalizer
        self.normalizers = norms
        self.train_set = VLAWindowDataset(self.paths, "train", self.window, norms, train=True, seed=self.seed)
        self.valid_set = VLAWindowDataset(self.paths, "valid", self.window, norms, train=False, seed=self.seed)
        if self.memory_cache_draws:  # the frozen VAE's latents once per demo and pre-pad draw, not every step
            field, draws = kind.history_key, self.memory_cache_draws
            self.train_set = CachedLatentDataset(self.train_set, vae, field, draws, seed=self.seed)
            self.valid_set = CachedLatentDataset(self.valid_set, vae, field, draws, seed=self.seed)

    def _single_task(self) -> str:
        # the policy gets one wrench normaliser: a per-task-normalised VAE needs one task per Stage-2 run
        tasks = sorted({store.file_task(p) for p in self.paths})
        if len(tasks) != 1:
            raise ValueError(f"memory.vae_checkpoint={self.memory.vae_checkpoint} normalises per task, and the "
                             f"Stage-2 data has tasks {tasks}: train one policy per task with it")
        return tasks[0]

    def data_meta(self) -> dict:
        """Facts about the data the policy and its checkpoint need (shapes, rates, statistics, windows)."""
        self.setup()
        item = self.train_set[0]
        with_files = {"files": [str(p) for p in self.paths], "tasks": sorted({d.task for d in self.train_set.demos})}
        lowdim = item["object_state"].shape[-1] if "object_state" in item else 0
        return {"lowdim_dim": int(lowdim), "action_dim": int(item["actions"].shape[-1]),
                "state_dim": int(item["state"].shape[-1]), "control_freq": float(self.train_set.demos[0].control_rate),
                "wrench_freq": float(self.train_set.demos[0].wrench_rate), "train_frames": len(self.train_set),
                "normalizers": normalizers_state_dict(self.normalizers), "window": self.window_dict(), **with_files}

    def window_dict(self) -> dict:
        w = self.window
        return {k: (sorted(v) if isinstance(v, frozenset) else list(v) if isinstance(v, tuple) else v)
                for k, v in vars(w).items()}

    def model_kwargs(self) -> dict:
        return {"data_meta": self.data_meta()}

    def train_dataloader(self) -> DataLoader:
        if self.items_per_history > 1:
            batches = self.train_set.history_group_batches(self.batch_size, self.items_per_history,
                                                           self.steps_per_epoch, self.seed, self.near_event)
            return DataLoader(self.train_set, batch_sampler=batches, collate_fn=vla_collate,
                              num_workers=self.num_workers, persistent_workers=self.num_workers > 0)
        sampler = self.train_set.sampler(self.steps_per_epoch * self.batch_size, self.seed, self.near_event)
        return DataLoader(self.train_set, batch_size=self.batch_size, sampler=sampler, collate_fn=vla_collate,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader:
        # a fixed, evenly spread subset of validation windows keeps validation cheap and comparable
        n = len(self.valid_set)
        step = max(n // max(self.val_items, 1), 1)
        subset = Subset(self.valid_set, list(range(0, n, step))[: self.val_items])
        return DataLoader(subset, batch_size=self.val_batch_size, shuffle=False, collate_fn=vla_collate,
                          num_workers=self.num_workers)
