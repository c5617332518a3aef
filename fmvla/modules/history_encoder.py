"""The frozen Stage-1 encoder that Stage 2 uses: a trained history VAE loaded from its checkpoint alone.

`load_history_encoder(path)` needs nothing but the checkpoint: the network config, the data pipeline
(stream, arm, rates, EMA alpha) and the training split's quantile statistics are stored in it by
`fmvla.lit.vae_module`. The encoder is always in eval mode with frozen weights and returns the
posterior MEAN (no sampling), as the paper's Stage 2 does.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fmvla.data.history_dataset import normalizer_for
from fmvla.data.wrench_pipeline import HistoryPipeline, QuantileNormalizer
from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig
from fmvla.utils import dataclass_from_dict

CHECKPOINT_KEY = "fmvla_history_vae"  # written by fmvla.lit.vae_module.HistoryVAEModule


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or not what the caller needs; the message names the file."""


def check_history(x: np.ndarray, channels: int, what: str = "history") -> np.ndarray:
    """A finite, non-empty (T, channels) array, or a ValueError that names the first bad sample."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != channels:
        raise ValueError(f"{what}: expected shape (T, {channels}), got {x.shape}")
    if x.shape[0] == 0:
        raise ValueError(f"{what}: empty history (T = 0); the encoder needs at least one sample")
    bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if bad.size:
        raise ValueError(f"{what}: NaN/inf at sample {int(bad[0])} (of {x.shape[0]})")
    return x


class FrozenHistoryEncoder(nn.Module):
    def __init__(self, vae: ForceVAE, pipeline: Mapping, kind: str = "force_vae", where: str | None = None):
        super().__init__()
        self.vae, self.kind = vae, kind
        self.pipeline = HistoryPipeline.from_dict(pipeline, where or f"{kind} pipeline")
        self.normalizer = QuantileNormalizer.from_state_dict(self.pipeline.normalizer)  # pooled over its tasks
        # Stage 1 with normalize_per_task: each task's own statistics (older checkpoints have none)
        self.task_normalizers = {str(t): QuantileNormalizer.from_state_dict(s)
                                 for t, s in (self.pipeline.task_normalizers or {}).items()}
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):  # frozen: stays in eval mode inside a training policy
        return super().train(False)

    @property
    def num_latents(self) -> int:
        return self.vae.cfg.num_latents

    @property
    def latent_dim(self) -> int:
        return self.vae.cfg.latent_dim

    @property
    def channels(self) -> int:
        return self.vae.cfg.in_dim

    # what every memory encoder exposes (fmvla.policy.memories): K tokens of the latent width
    num_tokens = num_latents
    out_dim = latent_dim

    def normalizer_for(self, task: str | None) -> QuantileNormalizer:
        """The statistics the encoder was trained with on `task`: the pooled ones, or the task's own when
        Stage 1 normalised per task (then the task must be one it was trained on)."""
        return normalizer_for(task, self.normalizer, self.task_normalizers, f"this {self.kind}")

    def process(self, raw: np.ndarray, task: str | None = None) -> np.ndarray:
        """Raw stream at the recording rate (N, C) -> normalised encoder frames (T, C), causally."""
        raw = check_history(raw, self.channels, f"{self.pipeline.stream} history")
        return self.normalizer_for(task).normalize(self.pipeline.process(raw))

    def _check_length(self, frames: int, caller: str) -> None:
        if frames > self.vae.cfg.max_frames:
            raise ValueError(f"{caller}: {frames} frames exceed the VAE's position scale "
                             f"max_frames={self.vae.cfg.max_frames} (train a VAE with a larger model.net.max_frames)")

    @torch.no_grad()
    def encode_frames(self, frames: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised frames (B, T, C) (+ mask True = valid) -> posterior means (B, K, d_z)."""
        if frames.ndim != 3 or frames.shape[-1] != self.channels:
            raise ValueError(f"encode_frames: expected (B, T, {self.channels}), got {tuple(frames.shape)}")
        if frames.shape[1] == 0:
            raise ValueError("encode_frames: empty history (T = 0)")
        self._check_length(frames.shape[1], "encode_frames")
        param = next(self.vae.parameters())
        mu, _ = self.vae.encode(frames.to(param), None if mask is None else mask.to(param.device))
        return mu

    @torch.no_grad()
    def encode_prefixes(self, frames: torch.Tensor, lengths, chunk: int = 128) -> torch.Tensor:
        """One normalised history (T, C) and prefix lengths (P,) -> the posterior mean of each frames[:n],
        (P, K, d_z), as `encode_frames` gives it for that prefix alone; `chunk` prefixes at a time."""
        if frames.ndim != 2 or frames.shape[-1] != self.channels:
            raise ValueError(f"encode_prefixes: expected (T, {self.channels}), got {tuple(frames.shape)}")
        self._check_length(frames.shape[0], "encode_prefixes")
        param = next(self.vae.parameters())
        frames, lengths = frames.to(param), torch.as_tensor(lengths, dtype=torch.long)
        means = [self.vae.encode_prefixes(frames, lengths[i:i + chunk])[0] for i in range(0, len(lengths), chunk)]
        return torch.cat(means) if means else frames.new_zeros(0, self.num_latents, self.latent_dim)

    def streaming(self, batch_size: int | None = None):
        """An online encoder over this VAE that caches past frames (equal to `encode_frames` to 1e-5)."""
        from fmvla.modules.force_vae_streaming import StreamingForceEncoder

        return StreamingForceEncoder(self.vae, batch_size)

    def encode(self, raw_history: np.ndarray, task: str | None = None) -> torch.Tensor:
        """The whole raw stream of one episode so far -> posterior mean (K, d_z)."""
        frames = torch.from_numpy(self.process(raw_history, task)).float()
        return self.encode_frames(frames[None])[0]


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated / not a torch file
        raise CheckpointError(f"checkpoint {path} is unreadable: {type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"checkpoint {path} has no 'state_dict' (not a Lightning checkpoint)")
    return ckpt


def encoder_from_config(net: dict, pipeline: Mapping, kind: str = "force_vae", where: str = "net",
                        pipeline_where: str | None = None) -> FrozenHistoryEncoder:
    """A frozen encoder (random weights until a state dict is loaded) from a stored net config + pipeline."""
    return FrozenHistoryEncoder(ForceVAE(dataclass_from_dict(ForceVAEConfig, net, where)), pipeline, kind,
                                pipeline_where)


def load_history_encoder(path: str | Path) -> FrozenHistoryEncoder:
    ckpt = read_checkpoint(path)
    meta = ckpt.get(CHECKPOINT_KEY)
    if meta is None:
        raise CheckpointError(f"checkpoint {path} is not a Stage-1 history VAE (no '{CHECKPOINT_KEY}' entry)")
    encoder = encoder_from_config(meta["net"], meta["pipeline"], meta.get("kind", "force_vae"), f"{path}: net",
                                  f"{path}: pipeline")
    vae = encoder.vae
    state = {k[len("vae."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("vae.")}
    missing, unexpected = vae.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path}: weights do not match its config "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    return encoder
