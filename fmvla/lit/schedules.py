"""Learning-rate schedules shared by both stages."""

from __future__ import annotations

import torch


def warmup_stable_decay(optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int | None = None,
                        decay_fraction: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up to the peak LR over `warmup_steps`, constant, then (decay_fraction > 0) a linear decay
    to zero over the last decay_fraction of `total_steps`. decay_fraction 0 is the paper's schedule
    (warm-up then constant)."""
    warmup = max(int(warmup_steps), 0)
    if not 0.0 <= decay_fraction <= 1.0:
        raise ValueError(f"model.lr_decay_fraction must be in [0, 1], got {decay_fraction}")
    if decay_fraction and (total_steps is None or total_steps <= 0):
        raise ValueError(f"model.lr_decay_fraction={decay_fraction} needs trainer.max_steps > 0 "
                         f"(the decay ends there), got {total_steps}")
    decay_start = total_steps - decay_fraction * total_steps if decay_fraction else float("inf")

    def factor(step: int) -> float:
        ramp = min(1.0, (step + 1) / warmup) if warmup else 1.0
        if step < decay_start:
            return ramp
        return ramp * max(0.0, (total_steps - step) / (total_steps - decay_start))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def fused_adamw_fits(trainer) -> bool:
    """Whether the run can use fused AdamW: it unscales gradients itself, which Lightning's mixed-precision
    plugins refuse alongside gradient clipping, so full-precision runs only."""
    return trainer.precision in ("32-true", "64-true")


def adamw_with_warmup(params, *, lr: float, betas=(0.9, 0.95), weight_decay: float = 0.0, warmup_steps: int = 1000,
                      total_steps: int | None = None, decay_fraction: float = 0.0, fused: bool = False):
    """The Lightning `configure_optimizers` answer: AdamW + the per-step warm-up / constant / decay schedule.
    fused: the fused implementation where the parameters allow it (CPU and CUDA floats): the same update, one
    kernel instead of a loop over tensors (timed in experiments/README.md, "Stage-2 step time")."""
    params = list(params)
    fused = fused and bool(params) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    optimizer = torch.optim.AdamW(params, lr=lr, betas=tuple(betas), weight_decay=weight_decay, fused=fused or None)
    scheduler = warmup_stable_decay(optimizer, warmup_steps, total_steps, decay_fraction)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
