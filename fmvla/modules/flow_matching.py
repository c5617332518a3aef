"""Flow matching as pi0.5 trains and samples it.

Convention (openpi): t = 1 is pure noise, t = 0 the data. Training draws t ~ Beta(1.5, 1) scaled into
[t_min, 1] (more weight near the noisy end), forms x_t = t * noise + (1 - t) * actions and regresses the
velocity u = noise - actions. Sampling integrates dx/dt = v from t = 1 to t = 0 with Euler steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor


def sample_time(batch: int, *, alpha: float = 1.5, beta: float = 1.0, t_min: float = 0.001,
                device=None, generator: torch.Generator | None = None) -> Tensor:
    """(batch,) times in [t_min, 1]: Beta(alpha, beta) * (1 - t_min) + t_min."""
    if generator is None:
        t = torch.distributions.Beta(alpha, beta).sample((batch,))
    else:  # Beta via two Gammas is not generator-aware; use the inverse CDF of Beta(a, 1) when beta == 1
        if beta != 1.0:
            raise ValueError("a seeded generator is supported for Beta(alpha, 1) only")
        t = torch.rand(batch, generator=generator) ** (1.0 / alpha)
    return (t * (1.0 - t_min) + t_min).to(device)


def interpolate(actions: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """x_t and the velocity target u = noise - actions, for t of shape (B,)."""
    tt = t.view(-1, *([1] * (actions.dim() - 1))).to(actions.dtype)
    return tt * noise + (1.0 - tt) * actions, noise - actions


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over the entries where mask (broadcastable to pred) is True."""
    m = mask.to(pred.dtype).expand_as(pred)
    return ((pred - target).pow(2) * m).sum() / m.sum().clamp_min(1.0)


@torch.no_grad()
def euler_sample(velocity: Callable[[Tensor, Tensor], Tensor], noise: Tensor, num_steps: int = 10) -> Tensor:
    """Integrate from x(1) = noise to x(0) with `num_steps` Euler steps; velocity(x_t, t (B,)) -> dx/dt."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    dt = -1.0 / num_steps
    x = noise
    for i in range(num_steps):
        t = torch.full((noise.shape[0],), 1.0 + i * dt, device=noise.device, dtype=noise.dtype)
        x = x + dt * velocity(x, t)
    return x


def sinusoidal_time_embedding(t: Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """pi0's sine-cosine embedding of t in [0, 1] over periods from min_period to max_period: (B, dim)."""
    if dim % 2:
        raise ValueError(f"time embedding width must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.double()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1).to(torch.float32)
