"""FM-VLA's memory and its modality ablations: a frozen Stage-1 VAE's K posterior means (memory=fm_vae,
force_only over the wrench; state_only over the joint state)."""

from __future__ import annotations

from torch import Tensor, nn

from fmvla.policy.memories.base import MemoryKind, register
from fmvla.shapes import WRENCH_DIM


@register
class VAEMemory(MemoryKind):
    name = "vae"
    histories = ("force", "joint_state")
    uses_vae_checkpoint = True

    def check(self) -> None:
        if not self.memory.vae_checkpoint:
            raise ValueError(f"memory ({self.memory.name}): encoder=vae needs memory.vae_checkpoint (a Stage-1 "
                             "checkpoint: python train.py +experiment=vae_stage1_cpu)")

    def build(self, cfg, vae: nn.Module | None) -> nn.Module:
        m = self.memory
        if vae is None:
            raise ValueError(f"memory ({m.name}): the VAE encoder was not loaded")
        expect = WRENCH_DIM if m.long_history == "force" else cfg.state_dim
        if vae.channels != expect:
            raise ValueError(f"memory.vae_checkpoint {m.vae_checkpoint}: a {vae.channels}-channel "
                             f"{vae.pipeline.stream} VAE, but memory.long_history={m.long_history} "
                             f"needs {expect} channels")
        return vae

    def encode(self, encoder, batch: dict) -> Tensor:
        # frozen, in eval mode, posterior means
        return encoder.encode_frames(batch[self.history_key], batch[f"{self.history_key}_mask"])
