"""The preset's EMA callback: torch's multi-tensor EMA, the same average as Lightning's per-tensor one."""

from __future__ import annotations

import lightning as L
import torch
from lightning.pytorch.callbacks import EMAWeightAveraging

from fmvla.lit.weight_ema import ForeachEMAWeightAveraging


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.LayerNorm(8), torch.nn.Linear(8, 2))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))  # an integer buffer is averaged too


def test_foreach_ema_equals_lightnings_per_tensor_ema():
    torch.manual_seed(0)
    module = _Tiny()
    averages = {}
    for name, cb in (("stock", EMAWeightAveraging(decay=0.9)), ("foreach", ForeachEMAWeightAveraging(decay=0.9))):
        cb.setup(None, module, "fit")
        averages[name] = cb._average_model
    assert averages["foreach"].multi_avg_fn is not None and averages["foreach"].avg_fn is None
    for _ in range(6):
        with torch.no_grad():
            for p in module.parameters():
                p.add_(torch.randn_like(p))
            module.steps += 1
        for avg in averages.values():
            avg.update_parameters(module)
    stock, fast = (dict(avg.module.named_parameters()) for avg in (averages["stock"], averages["foreach"]))
    moved = False
    for name, p in module.named_parameters():
        torch.testing.assert_close(fast[name], stock[name])
        moved |= not torch.allclose(fast[name], p)  # an average, not a copy of the latest weights
    assert moved
    assert averages["foreach"].module.steps == averages["stock"].module.steps
