"""Learning-rate schedules shared by both stages."""

from __future__ import annotations

import torch


def warmup_constant(optimizer: torch.optim.Optimizer, warmup_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up to the peak LR over `warmup_steps`, then constant (the paper's WSD without decay)."""
    warmup = max(int(warmup_steps), 0)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min(1.0, (step + 1) / warmup) if warmup else 1.0)


def adamw_with_warmup(params, *, lr: float, betas=(0.9, 0.95), weight_decay: float = 0.0, warmup_steps: int = 1000):
    """The Lightning `configure_optimizers` answer: AdamW + per-step warm-up/constant schedule."""
    optimizer = torch.optim.AdamW(params, lr=lr, betas=tuple(betas), weight_decay=weight_decay)
    return {"optimizer": optimizer,
            "lr_scheduler": {"scheduler": warmup_constant(optimizer, warmup_steps), "interval": "step"}}
