"""Architecture ablation FM-VLA (GRU): one GRU layer over the wrench history, trained end to end (memory=gru)."""

from __future__ import annotations

from torch import nn

from fmvla.modules.memory_encoders import GRUHistoryEncoder
from fmvla.policy.memories.base import MemoryKind, register
from fmvla.shapes import WRENCH_DIM


@register
class GRUMemory(MemoryKind):
    name = "gru"

    def build(self, cfg, vae) -> nn.Module:
        return GRUHistoryEncoder(WRENCH_DIM, self.memory.gru_hidden)  # streams online: HistoryMemory
