"""FM-VLA's memory (and the force-only / state-only ablations): a frozen Stage-1 VAE's K posterior means."""

from __future__ import annotations

from torch import Tensor, nn

from fmvla.data.vla_dataset import LONG_HISTORY_CHANNELS
from fmvla.policy.memories.base import MemoryKind, register


@register
class VAEMemory(MemoryKind):
    name = "vae"
    histories = ("force", "joint_state")
    uses_vae_checkpoint = True

    def check(self, m) -> None:
        if not m.vae_checkpoint:
            raise ValueError(f"memory ({m.name}): encoder=vae needs memory.vae_checkpoint (a Stage-1 "
                             "checkpoint: python train.py +experiment=vae_stage1_cpu)")

    def build(self, cfg, vae: nn.Module | None) -> nn.Module:
        m = cfg.memory
        if vae is None:
            raise ValueError(f"memory ({m.name}): the VAE encoder was not loaded")
        expect = LONG_HISTORY_CHANNELS[m.long_history] or cfg.state_dim
        if vae.channels != expect:
            raise ValueError(f"memory.vae_checkpoint {m.vae_checkpoint}: a {vae.channels}-channel "
                             f"{vae.pipeline.get('stream')} VAE, but memory.long_history={m.long_history} "
                             f"needs {expect} channels")
        return vae

    def encode(self, encoder, batch: dict) -> Tensor:
        key = self._key(batch)
        return encoder.encode_frames(batch[key], batch[f"{key}_mask"])  # frozen, eval, posterior mean

    def _key(self, batch: dict) -> str:
        from fmvla.data.vla_dataset import LONG_HISTORY_FIELDS

        return LONG_HISTORY_FIELDS[self.history_of(batch)]
