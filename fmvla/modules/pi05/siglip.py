"""SigLIP vision tower (+ PaliGemma's projector) with pi-MEM's parameter-free causal temporal attention.

Single image: conv patches + learned positions -> pre-LN blocks (LayerNorm, MHA with biases, GELU-tanh MLP)
-> post LayerNorm -> Linear to the LM width. Same computation as transformers' SiglipVisionModel followed by
PaliGemmaMultiModalProjector.

pi-MEM (paper App. B, after MEM): images (B, F, 3, H, W), frames oldest -> newest, the last one is now.
Every frame runs the spatial layers. After the spatial attention of layer i with (i+1) % temporal_every == 0,
each patch position attends causally over the F frames, reusing that layer's norm1 and q/k/v/out weights
(no new parameters), added residually. A fixed sinusoidal temporal embedding, exactly zero at the current
frame, is added to that attention's input. Only the current frame's tokens come out, so the language model
sees the same tokens as with one image. With F = 1 the temporal sub-blocks are skipped (a lone frame has
no history; attending to itself would still add out_proj(v_proj(.)) and break byte-identity with pi0.5).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fmvla.modules.pi05.config import VisionConfig


def temporal_embedding(num_frames: int, width: int, device=None, dtype=torch.float32) -> Tensor:
    """(F, width) sinusoid of each frame's offset d from now (d = F-1-f history steps), zero at d = 0.

    Choice: the standard transformer sinusoid shifted by its value at 0, pe(d) - pe(0) =
    [sin(w_k d), cos(w_k d) - 1]: it keeps every frequency's full phase information (sin alone cannot tell
    d from pi/w_k - d) while the current frame's row is exactly zero, so the current frame's temporal query
    matches the spatial one. Frequencies w_k = 10000^(-2k/width) as in "Attention is all you need".
    """
    if width % 2:
        raise ValueError(f"temporal embedding width must be even, got {width}")
    offsets = torch.arange(num_frames - 1, -1, -1, device=device, dtype=torch.float32)  # oldest first
    freqs = torch.exp(-math.log(10000.0) * torch.arange(0, width, 2, device=device, dtype=torch.float32) / width)
    angles = offsets[:, None] * freqs[None, :]
    emb = torch.cat([torch.sin(angles), torch.cos(angles) - 1.0], dim=-1)
    return emb.to(dtype)


class SiglipAttention(nn.Module):
    """Multi-head self-attention with biases; `causal` is used by the temporal pass."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(width, width)
        self.k_proj = nn.Linear(width, width)
        self.v_proj = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: Tensor, causal: bool = False) -> Tensor:
        B, L, W = x.shape
        q, k, v = (proj(x).view(B, L, self.heads, W // self.heads).transpose(1, 2)
                   for proj in (self.q_proj, self.k_proj, self.v_proj))
        out = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        return self.out_proj(out.transpose(1, 2).reshape(B, L, W))


class SiglipMLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipBlock(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.attn = SiglipAttention(cfg.width, cfg.heads)
        self.norm2 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.mlp = SiglipMLP(cfg.width, cfg.mlp_dim)

    def forward(self, x: Tensor, num_frames: int = 1, temporal: bool = False) -> Tensor:
        """x: (B*F, N, W), frames of one sample contiguous (oldest -> newest)."""
        x = x + self.attn(self.norm1(x))
        if temporal:
            x = x + self.temporal(x, num_frames)
        return x + self.mlp(self.norm2(x))

    def temporal(self, x: Tensor, num_frames: int) -> Tensor:
        """Causal attention along time per patch position, with this block's own norm1 and attention weights."""
        BF, N, W = x.shape
        B = BF // num_frames
        h = self.norm1(x).view(B, num_frames, N, W).transpose(1, 2).reshape(B * N, num_frames, W)
        h = h + temporal_embedding(num_frames, W, device=x.device, dtype=h.dtype)
        out = self.attn(h, causal=True)  # frame f attends to frames <= f
        return out.view(B, N, num_frames, W).transpose(1, 2).reshape(BF, N, W)


class VisionTower(nn.Module):
    """Images in [-1, 1] -> LM-width tokens: (B, 3, H, W) or, for pi-MEM, (B, F, 3, H, W) -> (B, N, out_width)."""

    def __init__(self, cfg: VisionConfig, out_width: int):
        super().__init__()
        self.cfg = cfg
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Parameter(torch.zeros(cfg.num_patches, cfg.width))
        self.blocks = nn.ModuleList(SiglipBlock(cfg) for _ in range(cfg.depth))
        self.post_norm = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.proj = nn.Linear(cfg.width, out_width)  # PaliGemma's multi_modal_projector
        self.temporal_layers = [i for i in range(cfg.depth) if (i + 1) % cfg.temporal_every == 0]
        self.apply(_init_weights)
        nn.init.normal_(self.pos_embed, std=0.02)

    @property
    def num_tokens(self) -> int:
        return self.cfg.num_patches

    def forward(self, images: Tensor, return_all_frames: bool = False) -> Tensor:
        """`return_all_frames` (pi-MEM inspection): (B, F, N, out_width) for every frame instead of the last."""
        if images.dim() == 4:
            images = images[:, None]
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, 3, H, W) or (B, F, 3, H, W), got {tuple(images.shape)}")
        B, num_frames, _, H, W = images.shape
        if (H, W) != (self.cfg.image_size, self.cfg.image_size):
            raise ValueError(f"images are {H}x{W}, the vision tower expects "
                             f"{self.cfg.image_size}x{self.cfg.image_size} (VisionConfig.image_size)")
        x = self.patch_embed(images.flatten(0, 1).to(self.patch_embed.weight.dtype))  # (B*F, W, h, w)
        x = x.flatten(2).transpose(1, 2) + self.pos_embed
        temporal = self.temporal_layers if num_frames > 1 else []
        for i, block in enumerate(self.blocks):
            x = block(x, num_frames, temporal=i in temporal)
            if temporal and i == temporal[-1] and not return_all_frames:
                # Past frames only feed the current one through temporal layers: none is left, drop them.
                x = x.view(B, num_frames, *x.shape[1:])[:, -1]
                num_frames, temporal = 1, []
        x = self.proj(self.post_norm(x))
        if return_all_frames:
            return x.view(B, num_frames, *x.shape[1:])
        return x.view(B, num_frames, *x.shape[1:])[:, -1]


def _init_weights(module: nn.Module) -> None:
    # Small normal init for training from scratch (the sim preset); pretrained weights overwrite it.
    if isinstance(module, (nn.Linear, nn.Conv2d)):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
