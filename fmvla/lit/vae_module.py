"""Stage 1 LightningModule: trains the Perceiver-IO Force-VAE (or the State-VAE) on long histories.

Thin over `fmvla.modules.force_vae`: the loss, the optimiser recipe of the paper (AdamW (0.9, 0.95),
warm-up then constant LR; grad-clip lives in the trainer config), logging of reconstruction, KL per
dimension and active dimensions, reconstruction plots, and a checkpoint that carries everything
`load_history_encoder` needs (network config + data pipeline + normalisation stats).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.nn import functional as F

from fmvla.lit.recon_metrics import event_recon_scores
from fmvla.lit.schedules import adamw_with_warmup, fused_adamw_fits
from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig, vae_loss
from fmvla.modules.history_encoder import CHECKPOINT_KEY
from fmvla.utils import dataclass_from_dict


def random_query_index(mask: torch.Tensor, num_queries: int, generator=None) -> torch.Tensor:
    """(B, num_queries) frame indices drawn uniformly from each item's valid (left-aligned) frames.

    Perceiver IO decodes any set of time queries, so reconstructing a random subset per step gives an
    unbiased estimate of the full masked MSE at a fraction of the decoder's per-frame cost."""
    lengths = mask.sum(dim=1, keepdim=True).clamp_min(1)
    u = torch.rand(mask.shape[0], num_queries, generator=generator, device=mask.device)
    return (u * lengths).long().clamp_max(lengths - 1)


def running_median(frames: torch.Tensor, mask: torch.Tensor, window: int) -> torch.Tensor:
    """(B, T, C) median of each item's valid frames over a centred window of ~`window` frames.

    Taken on a grid of every `window // 20`-th frame and interpolated between grid points: a spike shorter
    than half the window leaves it at the baseline, while slow drifts (a force channel wandering as the
    arm moves) follow it."""
    step = max(window // 20, 1)
    half = max(window // (2 * step), 1)
    grid = frames.masked_fill(~mask[..., None], float("nan"))[:, ::step].transpose(1, 2)  # (B, C, T')
    padded = F.pad(grid, (half, half), value=float("nan"))
    median = padded.unfold(-1, 2 * half + 1, 1).nanmedian(dim=-1).values
    position = torch.arange(frames.shape[1], device=frames.device, dtype=frames.dtype) / step
    lo = position.floor().long().clamp_max(median.shape[-1] - 1)
    hi = (lo + 1).clamp_max(median.shape[-1] - 1)
    at_lo, at_hi = median[..., lo], median[..., hi]
    at_hi = torch.where(torch.isnan(at_hi), at_lo, at_hi)  # past an item's last valid grid point: hold it
    frac = position - lo.to(frames.dtype)
    return (at_lo + (at_hi - at_lo) * frac).transpose(1, 2).nan_to_num(0.0)


def contact_query_index(frames: torch.Tensor, mask: torch.Tensor, num_queries: int, contact_share: float,
                        unbiased: bool = True, window: int = 61,
                        generator=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, num_queries) frame indices and (B, num_queries) loss weights, drawn from a mixture of the uniform
    density over each item's valid frames (1 - contact_share) and one proportional to the frame's
    deviation from its running median over `window` frames (contact_share).

    Contacts are a few percent of an episode's frames, so a uniform subset holds a handful of them per
    item; this draws them ~contact_share of the time. With `unbiased` the weights are the importance
    ratios (uniform / mixture), so the weighted loss still estimates the full masked MSE (the paper's
    objective) with less variance where the error is; without, they are ones (the loss leans to contacts)."""
    if not 0.0 <= contact_share <= 1.0:
        raise ValueError(f"model.decode_contact_share must be in [0, 1], got {contact_share}")
    valid = mask.to(frames.dtype)
    lengths = valid.sum(dim=1, keepdim=True).clamp_min(1.0)
    deviation = (frames - running_median(frames, mask, window)).abs().sum(dim=-1) * valid
    total = deviation.sum(dim=1, keepdim=True)
    # an item with no deviation at all (a flat history) falls back to uniform
    contact = torch.where(total > 0, deviation / total.clamp_min(1e-12), valid / lengths)
    density = (1.0 - contact_share) * valid / lengths + contact_share * contact
    index = torch.multinomial(density, num_queries, replacement=True, generator=generator)
    if not unbiased:
        return index, torch.ones_like(index, dtype=frames.dtype)
    weight = (1.0 / lengths) / torch.gather(density, 1, index)
    return index, weight


class HistoryVAEModule(L.LightningModule):
    def __init__(self, *, net: dict | None = None, beta: float = 1e-3, free_bits: float = 0.5,
                 lr: float = 3e-4, betas=(0.9, 0.95), weight_decay: float = 0.01, warmup_steps: int = 1000,
                 lr_decay_fraction: float = 0.0, decode_frames: int | None = None,
                 decode_contact_share: float = 0.0, decode_unbiased: bool = True, pipeline: dict | None = None,
                 plot_every_n_epochs: int = 1, kind: str = "force_vae", run_config: dict | None = None):
        super().__init__()
        self.save_hyperparameters()
        self.net_config = dataclass_from_dict(ForceVAEConfig, net, "model.net")
        self.vae = ForceVAE(self.net_config)
        self.pipeline = pipeline or {}
        channels = self.pipeline.get("channels")
        if channels is not None and channels != self.net_config.in_dim:
            raise ValueError(f"model.net.in_dim = {self.net_config.in_dim} but the data stream "
                             f"'{self.pipeline.get('stream')}' has {channels} channels")

    # ----------------------------------------------------------------- steps
    def _step(self, batch, stage: str, query_frames: int | None):
        frames, mask = batch
        mu, logvar = self.vae.encode(frames, mask)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        if query_frames:
            if self.hparams.decode_contact_share > 0:
                window = int(2.0 * float(self.pipeline.get("rate", 30.0))) + 1  # 2 s: a press spike lasts ~0.3 s
                index, q_mask = contact_query_index(frames, mask, query_frames, self.hparams.decode_contact_share,
                                                    self.hparams.decode_unbiased, window)
            else:
                index = random_query_index(mask, query_frames)
                q_mask = torch.ones_like(index, dtype=torch.bool)
            target = torch.gather(frames, 1, index[..., None].expand(-1, -1, frames.shape[-1]))
        else:
            index = torch.arange(frames.shape[1], device=frames.device).expand(frames.shape[0], -1)
            target, q_mask = frames, mask
        recon = self.vae.decode(z, index)
        loss, parts = vae_loss(recon, target, q_mask, mu, logvar, self.hparams.beta, self.hparams.free_bits)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{stage} loss is {loss.item()} at step {self.global_step} "
                                     f"(recon {parts['recon'].item()}, kl {parts['kl'].item()})")
        bs = frames.shape[0]
        self.log(f"{stage}/loss", loss, prog_bar=stage == "train", batch_size=bs)
        self.log(f"{stage}/recon", parts["recon"], prog_bar=True, batch_size=bs)
        self.log(f"{stage}/kl_per_dim", parts["kl"], batch_size=bs)
        self.log(f"{stage}/active_dims", parts["active_dims"].float(), batch_size=bs)
        self.log(f"{stage}/frames", float(mask.sum(dim=1).float().mean()), batch_size=bs)
        return loss

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train", self.hparams.decode_frames)

    def validation_step(self, batch, batch_idx):
        return self._step(batch, "valid", None)  # validation reconstructs every valid frame

    def configure_optimizers(self):
        h = self.hparams
        return adamw_with_warmup(self.parameters(), lr=h.lr, betas=h.betas, weight_decay=h.weight_decay,
                                 warmup_steps=h.warmup_steps, total_steps=self.trainer.max_steps,
                                 decay_fraction=h.lr_decay_fraction, fused=fused_adamw_fits(self.trainer))

    # ----------------------------------------------------------------- plots
    @torch.no_grad()
    def reconstruct(self, frames: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(frames, dtype=torch.float32, device=self.device)[None]
        mu, _ = self.vae.encode(x)
        return self.vae.decode(mu, torch.arange(x.shape[1], device=self.device)[None])[0].cpu().numpy()

    def on_validation_epoch_end(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "event_examples") or self.trainer.sanity_checking:
            return
        examples = dm.event_examples()
        was_training = self.vae.training
        self.vae.eval()
        recons = {id(ex): self.reconstruct(ex.frames) for ex in examples}
        self.vae.train(was_training)
        rate = float(self.pipeline.get("rate", 30.0))
        scores = event_recon_scores(examples, [recons[id(ex)] for ex in examples], rate)
        for name, value in scores.items():  # whether the contacts are drawn, which valid/recon cannot tell
            self.log(f"valid/{name}", value, sync_dist=False)
        every = max(int(self.hparams.plot_every_n_epochs or 0), 0)
        if not every or not self.trainer.is_global_zero or self.current_epoch % every:
            return
        from fmvla.viz.recon_plot import plot_reconstructions

        shown = dm.plot_examples()
        out = Path(self.trainer.default_root_dir) / "plots" / f"recon_step{self.global_step:07d}.png"
        plot_reconstructions(shown, [recons[id(ex)] for ex in shown], out, rate=rate,
                             title=f"{self.hparams.kind} step {self.global_step}")
        for logger in self.loggers:
            if hasattr(logger, "log_image"):  # WandbLogger
                logger.log_image(key="valid/reconstruction", images=[str(out)], step=self.global_step)

    # ----------------------------------------------------------------- checkpoint
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CHECKPOINT_KEY] = {"kind": self.hparams.kind, "net": asdict(self.net_config),
                                      "pipeline": self.pipeline, "run_config": self.hparams.run_config}

