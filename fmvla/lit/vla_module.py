"""Stage 2 LightningModule: flow-matching fine-tuning of the pi0.5-style policy with a memory variant.

Thin over `fmvla.policy.model.VLAPolicy`. The checkpoint carries everything `load_policy` needs: the
policy and backbone configs, the data normalisers and window settings, the task, and (inside the
state dict) the frozen VAE's weights with its pipeline, so a policy runs from its checkpoint alone.
"""

from __future__ import annotations

import logging
from dataclasses import asdict

import lightning as L
import torch

from fmvla.lit.schedules import adamw_with_warmup, fused_adamw_fits
from fmvla.modules.force_vae import ForceVAEConfig
from fmvla.policy.checkpoint import CHECKPOINT_KEY, build_policy
from fmvla.policy.pretrained import (
    UNSET,
    apply_freezing,
    check_weights_given,
    load_pretrained,
    split_backbone,
)
from fmvla.utils import dataclass_from_dict

log = logging.getLogger(__name__)


def out_of_memory_message(batch_size: int, backbone: dict) -> str:
    """What to change when a Stage-2 batch does not fit on the GPU (instead of CUDA's allocator dump)."""
    _, opts = split_backbone(backbone)
    used = torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else float("nan")
    total = torch.cuda.get_device_properties(0).total_memory / 2**30 if torch.cuda.is_available() else float("nan")
    tips = [f"a smaller data.batch_size (now {batch_size}; trainer.accumulate_grad_batches keeps the effective batch)"]
    if not opts.gradient_checkpointing:
        tips.append("backbone.gradient_checkpointing=true")
    if not opts.train_expert_only:
        tips.append("backbone.freeze_vision=true or backbone.train_expert_only=true")
    return (f"Stage 2: a batch of {batch_size} does not fit on the GPU (peak {used:.1f} of {total:.1f} GiB); "
            f"try {', or '.join(tips)}; trainer.precision=bf16-mixed if not set (README: Fine-tune pi0.5 on a GPU)")


class VLAModule(L.LightningModule):
    def __init__(self, *, policy: dict, backbone: dict, lr: float = 5e-5, betas=(0.9, 0.95),
                 weight_decay: float = 1e-10, warmup_steps: int = 1000, lr_decay_fraction: float = 0.0,
                 data_meta: dict | None = None, compile_training: bool = False,
                 run_config: dict | None = None, vae_net: dict | None = None, vae_pipeline: dict | None = None):
        super().__init__()
        self.save_hyperparameters()
        self.data_meta = dict(data_meta or {})
        policy = dict(policy)
        for key in ("lowdim_dim", "action_dim", "state_dim", "control_freq"):  # facts of the data
            if key in self.data_meta:
                policy[key] = self.data_meta[key]
        self.policy_dict = policy
        _, opts = split_backbone(backbone)
        check_weights_given(opts)
        self.policy = build_policy(policy, backbone, vae_pipeline, vae_net)
        if opts.pretrained and opts.pretrained != UNSET:
            report = load_pretrained(self.policy, opts.pretrained)
            self.hparams["pretrained_report"] = report  # saved with the checkpoint's hyperparameters
            log.info("backbone.pretrained: %d tensors from %s (sha256 %s), %d skipped, new: %s", report["loaded"],
                     report["path"], report["sha256"][:12], len(report["ignored"]), report["new"])
        self.frozen = apply_freezing(self.policy, opts)
        # the checkpoint carries the tokenizer itself: a robot loading it needs no tokenizer.model path
        sp = getattr(self.policy.tokenizer, "sp", None)
        self.tokenizer_model = sp.serialized_model_proto() if sp is not None else None
        memory = self.policy.memory
        if memory is not None and memory.kind.uses_vae_checkpoint:  # stored: a checkpoint rebuilds it without the file
            vae = memory.encoder
            self.hparams["vae_net"] = asdict(vae.vae.cfg)
            self.hparams["vae_pipeline"] = vae.pipeline.to_dict()

    def on_fit_start(self) -> None:
        # the parameter counts beside the hyperparameters (wandb config, CSV hparams.yaml): rows compare by them
        counts = {"params_total": sum(p.numel() for p in self.policy.parameters()),
                  "params_trainable": sum(p.numel() for p in self.policy.parameters() if p.requires_grad)}
        for logger in self.loggers:
            logger.log_hyperparams(counts)

    def on_train_start(self) -> None:
        # after the callbacks' setup (the EMA callback copies the module there), so no copy holds the compiled function
        if self.hparams.compile_training:
            self.policy.compile_for_training()

    def training_step(self, batch, batch_idx):
        try:
            loss, info = self.policy.loss(batch)
        except torch.cuda.OutOfMemoryError as e:
            raise RuntimeError(out_of_memory_message(batch["state"].shape[0], self.hparams.backbone)) from e
        if not torch.isfinite(loss):
            raise FloatingPointError(f"train loss is {loss.item()} at step {self.global_step}")
        bs = batch["state"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        for k, v in info.items():
            self.log(f"train/{k}", v, batch_size=bs)
        if self.data_meta.get("train_frames"):  # passes over the training frames so far: what a step budget buys
            seen = (self.global_step + 1) * bs * self.trainer.world_size
            self.log("train/frame_epochs", seen / self.data_meta["train_frames"], batch_size=bs)
        return loss

    def validation_step(self, batch, batch_idx):
        gen = torch.Generator().manual_seed(1000 + batch_idx)  # same t and noise every validation: comparable
        loss, info = self.policy.loss(batch, generator=gen)
        bs = batch["state"].shape[0]
        info["action_l1"] = self.open_loop_error(batch, gen)
        self.log("valid/loss", loss, prog_bar=True, batch_size=bs)
        for k, v in info.items():
            self.log(f"valid/{k}", v, batch_size=bs)
        return loss

    def open_loop_error(self, batch: dict, generator: torch.Generator) -> torch.Tensor:
        """Mean |sampled - demonstrated| normalised action over the real dims and steps: what the robot would
        execute, where the flow loss only scores velocities (fixed noise, so validations are comparable)."""
        p = self.policy
        noise = torch.randn(batch["state"].shape[0], p.cfg.horizon, p.target_dim, generator=generator)
        sampled = p.sample_actions(batch, noise=noise.to(batch["state"].device))
        mask = batch["action_pad_mask"][..., None].to(sampled.dtype)
        err = (sampled - batch["actions"].to(sampled.dtype)).abs() * mask
        return err.sum() / (mask.sum() * sampled.shape[-1]).clamp_min(1.0)

    def configure_optimizers(self):
        h = self.hparams
        params = [p for p in self.parameters() if p.requires_grad]  # the frozen VAE has none
        return adamw_with_warmup(params, lr=h.lr, betas=h.betas, weight_decay=h.weight_decay,
                                 warmup_steps=h.warmup_steps, total_steps=self.trainer.max_steps,
                                 decay_fraction=h.lr_decay_fraction, fused=fused_adamw_fits(self.trainer))

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Resuming: the memory encoder must be the one the checkpoint was trained with."""
        from fmvla.modules.history_encoder import CheckpointError

        stored = (checkpoint.get(CHECKPOINT_KEY) or {}).get("vae_net")
        current = self.hparams.get("vae_net")
        if not (stored and current):
            return
        # through the dataclass: a field added since the checkpoint was written takes its default
        stored = asdict(dataclass_from_dict(ForceVAEConfig, stored, "checkpoint vae_net"))
        current = asdict(dataclass_from_dict(ForceVAEConfig, current, "vae_net"))
        if stored != current:
            diff = ", ".join(f"{k}: {stored[k]!r} -> {current[k]!r}" for k in sorted(stored) if stored[k] != current[k])
            raise CheckpointError(
                f"the checkpoint was trained with a VAE of K={stored['num_latents']} (d_z {stored['latent_dim']}), "
                f"but memory.vae_checkpoint={self.policy.cfg.memory.vae_checkpoint} has K={current['num_latents']} "
                f"(d_z {current['latent_dim']}); differing fields (checkpoint -> now): {diff}")

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CHECKPOINT_KEY] = {"policy": self.policy_dict, "backbone": self.hparams.backbone,
                                      "data_meta": self.data_meta, "vae_net": self.hparams.get("vae_net"),
                                      "vae_pipeline": self.hparams.get("vae_pipeline"),
                                      "run_config": self.hparams.run_config,
                                      "pretrained": self.hparams.get("pretrained_report"),
                                      "tokenizer_model": self.tokenizer_model}
