"""Architecture ablation FM-VLA (GRU): one GRU layer over the wrench history, trained end to end (memory=gru)."""

from __future__ import annotations

from torch import Tensor, nn

from fmvla.modules.memory_encoders import GRUHistoryEncoder
from fmvla.policy.memories.base import MemoryKind, register
from fmvla.shapes import WRENCH_DIM


@register
class GRUMemory(MemoryKind):
    name = "gru"

    shares_history_prefixes = True  # data.items_per_history > 1: one pass per history group

    def build(self, cfg, vae) -> nn.Module:
        return GRUHistoryEncoder(WRENCH_DIM, self.memory.gru_hidden, self.memory.gru_frames_per_step)  # streams online: HistoryMemory

    def encode(self, encoder: nn.Module, batch: dict) -> Tensor:
        frames = batch[self.history_key].to(encoder.gru.weight_ih_l0.dtype)
        return encoder(frames, batch[f"{self.history_key}_mask"], batch.get("history_group"))
