"""Perceiver-IO VAE over wrench histories (the paper's Force-VAE, appendix "Architecture details").

encoder: per-frame MLP(wrench) ++ Fourier(absolute frame index) -> width tokens; K learnable latents
         cross-attend to them (2 blocks, 1 head, head-dim 64), then 10 latent self-attention blocks
         (8 heads, head-dim 32, dropout 0.1); per-latent linear heads give (mu, log sigma^2), d_z each.
decoder: Fourier-encoded time queries cross-attend to the latents (2 blocks, 8 heads) -> frames.
loss:    masked reconstruction MSE + beta * mean over (k, j) of max(KL_kj, free_bits).

Positions are absolute frame indices scaled by a fixed `max_frames`, so a frame's encoding never
changes as the history grows (what the streaming encoder relies on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

FOURIER_SPACINGS = ("log", "linear")


@dataclass
class ForceVAEConfig:
    in_dim: int = 6
    width: int = 384
    num_latents: int = 8  # K
    latent_dim: int = 96  # d_z
    fourier_bands: int = 32
    fourier_max_freq: float = 1500.0
    # log | linear: see fourier_features. conf/model/force_vae.yaml sets log; the default stays linear because
    # a checkpoint saved before this field existed was trained with linear bands
    fourier_spacing: str = "linear"
    max_frames: int = 3000  # positions are index / max_frames: fixed, so past encodings never move (see conf)
    enc_cross_blocks: int = 2
    enc_cross_head_dim: int = 64
    self_blocks: int = 10
    self_heads: int = 8
    self_head_dim: int = 32
    dec_cross_blocks: int = 2
    dec_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    input_dropout: float = 0.2

    def __post_init__(self):
        if self.fourier_spacing not in FOURIER_SPACINGS:
            raise ValueError(f"net.fourier_spacing: {self.fourier_spacing!r} not in {FOURIER_SPACINGS}")


def fourier_features(index: torch.Tensor, max_frames: int, bands: int, max_freq: float,
                     spacing: str) -> torch.Tensor:
    """(..., ) frame indices -> (..., 2 * bands + 1) [p, sin(pi f p), cos(pi f p)], p = index / max_frames,
    f from 1 to max_freq / 2.

    spacing "log" (geometric bands) encodes every position uniquely. "linear" (Perceiver's linspace) has a
    constant band gap df, so the sinusoids nearly repeat every 2 * max_frames / df frames (~250 frames =
    8 s for 32 bands, f_max 1500, 3000 frames): a decoder query, which is position only, then sees almost
    the same code at t and t + 8 s and cannot place one contact peak without its ghosts."""
    if spacing not in FOURIER_SPACINGS:
        raise ValueError(f"fourier spacing: {spacing!r} not in {FOURIER_SPACINGS}")
    p = index.float() / max_frames
    if spacing == "log":
        freqs = torch.logspace(0.0, math.log10(max_freq / 2.0), bands, device=index.device)
    else:
        freqs = torch.linspace(1.0, max_freq / 2.0, bands, device=index.device)
    angles = math.pi * p[..., None] * freqs
    return torch.cat([p[..., None], torch.sin(angles), torch.cos(angles)], dim=-1)


class Attention(nn.Module):
    def __init__(self, q_dim: int, kv_dim: int, heads: int, head_dim: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        inner = heads * head_dim
        self.q, self.k, self.v = nn.Linear(q_dim, inner), nn.Linear(kv_dim, inner), nn.Linear(kv_dim, inner)
        self.out = nn.Linear(inner, q_dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, Lq, _ = x.shape
        split = lambda t: t.view(t.shape[0], -1, self.heads, self.head_dim).transpose(1, 2)  # noqa: E731
        q, k, v = split(self.q(x)), split(self.k(ctx)), split(self.v(ctx))
        if ctx.shape[0] == 1 and B > 1:  # one context shared by every query row: its keys/values projected once
            k, v = k.expand(B, -1, -1, -1), v.expand(B, -1, -1, -1)
        mask = None if ctx_mask is None else ctx_mask[:, None, None, :]  # True = attend
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out(out.transpose(1, 2).reshape(B, Lq, -1))


class Block(nn.Module):
    """Pre-norm (cross- or self-) attention + MLP, both residual."""

    def __init__(self, dim: int, ctx_dim: int | None, heads: int, head_dim: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.cross = ctx_dim is not None
        self.norm_q = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(ctx_dim) if self.cross else None
        self.attn = Attention(dim, ctx_dim or dim, heads, head_dim, dropout)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x, ctx=None, ctx_mask=None):
        q = self.norm_q(x)
        kv = self.norm_ctx(ctx) if self.cross else q
        x = x + self.attn(q, kv, ctx_mask)
        return x + self.mlp(self.norm_mlp(x))


class ForceVAE(nn.Module):
    def __init__(self, cfg: ForceVAEConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ForceVAEConfig()
        fdim = 2 * cfg.fourier_bands + 1
        self.input_mlp = nn.Sequential(nn.Linear(cfg.in_dim, cfg.width), nn.GELU(), nn.Linear(cfg.width, cfg.width))
        self.input_proj = nn.Linear(cfg.width + fdim, cfg.width)  # MLP(frame) ++ Fourier(index) -> token
        self.input_dropout = nn.Dropout(cfg.input_dropout)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, cfg.width) * 0.02)
        self.enc_cross = nn.ModuleList(Block(cfg.width, cfg.width, 1, cfg.enc_cross_head_dim, cfg.mlp_ratio, 0.0)
                                       for _ in range(cfg.enc_cross_blocks))
        self.enc_self = nn.ModuleList(Block(cfg.width, None, cfg.self_heads, cfg.self_head_dim, cfg.mlp_ratio,
                                            cfg.dropout) for _ in range(cfg.self_blocks))
        self.enc_norm = nn.LayerNorm(cfg.width)
        # one (mu, log var) head per latent index: the K tokens play different roles
        self.head_w = nn.Parameter(torch.randn(cfg.num_latents, cfg.width, 2 * cfg.latent_dim) / math.sqrt(cfg.width))
        self.head_b = nn.Parameter(torch.zeros(cfg.num_latents, 2 * cfg.latent_dim))
        self.z_proj = nn.Linear(cfg.latent_dim, cfg.width)
        self.query_proj = nn.Linear(fdim, cfg.width)
        dec_head_dim = cfg.width // cfg.dec_heads
        self.dec_cross = nn.ModuleList(Block(cfg.width, cfg.width, cfg.dec_heads, dec_head_dim, cfg.mlp_ratio, 0.0)
                                       for _ in range(cfg.dec_cross_blocks))
        self.out = nn.Sequential(nn.LayerNorm(cfg.width), nn.Linear(cfg.width, cfg.in_dim))

    # ------------------------------------------------------------------ pieces
    def fourier(self, index: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        return fourier_features(index, c.max_frames, c.fourier_bands, c.fourier_max_freq, c.fourier_spacing)

    def embed_frames(self, frames: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Per-frame tokens (B, T, width); depend only on each frame and its absolute index."""
        h = self.input_mlp(frames)
        return self.input_proj(torch.cat([h, self.fourier(index).to(h.dtype)], dim=-1))

    def encode(self, frames: torch.Tensor, mask: torch.Tensor | None = None, index: torch.Tensor | None = None):
        """frames (B, T, in_dim), mask (B, T) True = valid -> (mu, logvar), each (B, K, d_z)."""
        B, T, _ = frames.shape
        if index is None:
            index = torch.arange(T, device=frames.device).expand(B, T)
        tokens = self.input_dropout(self.embed_frames(frames, index))
        return self._encode_tokens(tokens, mask, B)

    def _encode_tokens(self, tokens: torch.Tensor, mask: torch.Tensor | None, rows: int):
        """Frame tokens (B or 1, T, width) -> (mu, logvar) of `rows` posteriors (a single token row is shared)."""
        x = self.latents.expand(rows, -1, -1)
        for block in self.enc_cross:
            x = block(x, tokens, mask)
        for block in self.enc_self:
            x = block(x)
        stats = torch.einsum("bkw,kwd->bkd", self.enc_norm(x), self.head_w) + self.head_b
        mu, logvar = stats.chunk(2, dim=-1)
        return mu, logvar.clamp(-20.0, 10.0)

    def encode_prefixes(self, frames: torch.Tensor, lengths: torch.Tensor):
        """One history (T, in_dim) and prefix lengths (P,) -> (mu, logvar), each (P, K, d_z): what `encode`
        gives for each frames[:n] alone (frame tokens depend only on the frame and its index, so they are
        embedded once and each posterior attends to its prefix's tokens). Eval mode: no input dropout."""
        T = frames.shape[0]
        if lengths.numel() and (int(lengths.min()) < 1 or int(lengths.max()) > T):
            raise ValueError(f"encode_prefixes: prefix lengths must lie in [1, {T}], got "
                             f"[{int(lengths.min())}, {int(lengths.max())}]")
        index = torch.arange(T, device=frames.device)
        tokens = self.embed_frames(frames[None], index[None])
        mask = index[None, :] < lengths.to(frames.device)[:, None]
        return self._encode_tokens(tokens, mask, len(lengths))

    def decode(self, z: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """z (B, K, d_z), query frame indices (B, Tq) -> reconstructed frames (B, Tq, in_dim)."""
        ctx = self.z_proj(z)
        q = self.query_proj(self.fourier(index))
        for block in self.dec_cross:
            q = block(q, ctx)
        return self.out(q)

    def forward(self, frames, mask=None, query_index=None):
        mu, logvar = self.encode(frames, mask)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        B, T, _ = frames.shape
        if query_index is None:
            query_index = torch.arange(T, device=frames.device).expand(B, T)
        return self.decode(z, query_index), mu, logvar


def kl_per_dim(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, 1)) per latent dimension, averaged over the batch: (K, d_z)."""
    return (0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)).mean(dim=0)


def vae_loss(recon, target, mask, mu, logvar, beta: float = 1e-3, free_bits: float = 0.5):
    """Masked reconstruction MSE over valid frames + beta * mean_kj max(KL_kj, free_bits).

    `mask` is bool (valid frames) or float per-frame weights (a weighted mean: importance-sampled queries).
    Below the floor a dimension's KL term is constant, so it gets no gradient (no posterior collapse)."""
    valid = mask[..., None].to(recon.dtype)
    recon_loss = ((recon - target).pow(2) * valid).sum() / (valid.sum() * target.shape[-1]).clamp_min(1.0)
    kl = kl_per_dim(mu, logvar)
    kl_term = torch.clamp(kl, min=free_bits).mean()
    return recon_loss + beta * kl_term, {"recon": recon_loss.detach(), "kl": kl.mean().detach(),
                                          "active_dims": (kl > free_bits).sum().detach()}
