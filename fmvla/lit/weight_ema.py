"""The EMA of the weights (preset/sim), updated with one foreach lerp per dtype group.

Lightning's EMAWeightAveraging updates tensor by tensor in Python (`avg_fn`); this is the same average,
decay * ema + (1 - decay) * current, as torch's multi-tensor EMA (timed in experiments/README.md, "Stage-2 step
time").
"""

from __future__ import annotations

from lightning.pytorch.callbacks import EMAWeightAveraging
from torch.optim.swa_utils import get_ema_multi_avg_fn


class ForeachEMAWeightAveraging(EMAWeightAveraging):
    def __init__(self, decay: float = 0.999, **kwargs):
        super().__init__(decay=decay, **kwargs)
        # AveragedModel takes one of the two: the per-tensor avg_fn the parent set, or the multi-tensor one
        self._kwargs.pop("avg_fn")
        self._kwargs["multi_avg_fn"] = get_ema_multi_avg_fn(decay)
