"""Architecture ablation FM-VLA (Q-Former): learned queries cross-attending to the wrench history, trained
end to end (memory=qformer)."""

from __future__ import annotations

from torch import nn

from fmvla.modules.memory_encoders import QFormerHistoryEncoder
from fmvla.policy.memories.base import MemoryKind, register
from fmvla.shapes import WRENCH_DIM


@register
class QFormerMemory(MemoryKind):
    name = "qformer"

    def build(self, cfg, vae) -> nn.Module:
        m = self.memory
        return QFormerHistoryEncoder(WRENCH_DIM, m.qformer_queries, m.qformer_layers, m.qformer_heads,
                                     m.qformer_width, frames_per_token=m.qformer_frames_per_token)
