"""Gemma decoder pieces and pi0.5's two-stream transformer (PaliGemma's Gemma + the action expert).

Every layer holds two parameter streams that meet in one attention: the "prefix" stream (the language model:
image + text tokens) and the "suffix" stream (the action expert: noisy actions, memory tokens). Each stream
normalises and projects its own tokens; keys/values of both are concatenated along the sequence and one
masked attention runs over all of them; each stream then applies its own output projection and MLP.

Time conditioning (pi0.5's adaRMS, as openpi's `gemma.py` RMSNorm and `_gated_residual`): the suffix's norms
have no learned weight; a Linear(cond_dim, 3 * width), zero-initialised (weight and bias, as flax's Dense),
gives scale, shift and gate:
    y = rms(x) * (1 + scale) + shift          the normalised branch input
    x = x + branch(y) * gate                  the residual, gated with the raw gate (no 1 + gate)
So at zero init a suffix block is the identity (DiT's adaLN-Zero) and the expert's output is its final
normalisation of the input; the gate learns to open from the conditioning. The raw gate is what the pi05
checkpoints were trained with, so we keep it. `cond=None` means no modulation at all: scale = shift = 0 and
an ungated residual, i.e. a plain Gemma with unit norm weights (pi0's expert, and what the tests compare
with transformers).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import Tensor, nn

from fmvla.modules.pi05.config import GemmaConfig, check_streams_compatible

# One (key, value) pair per layer, after RoPE, shaped (B, kv_heads, L, head_dim).
KVCache = list[tuple[Tensor, Tensor]]


def rms_normalize(x: Tensor, eps: float) -> Tensor:
    """x / rms(x) in float32 (returned in float32)."""
    x = x.float()
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


class RMSNorm(nn.Module):
    """Gemma's RMSNorm: scale by (1 + weight), weight zero-initialised, computed in float32."""

    def __init__(self, width: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(width))

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, None]:
        # Same (out, gate) signature as AdaRMSNorm so a layer treats both streams alike.
        return (rms_normalize(x, self.eps) * (1.0 + self.weight.float())).to(x.dtype), None


class AdaRMSNorm(nn.Module):
    """RMS normalisation modulated by `cond`: returns (rms(x) * (1 + scale) + shift, gate); see module doc."""

    def __init__(self, width: int, cond_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * width)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.dense.weight)
        nn.init.zeros_(self.dense.bias)

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        normed = rms_normalize(x, self.eps)
        if cond is None:
            return normed.to(x.dtype), None
        modulation = self.dense(cond)  # (B, 3W): one modulation per sample, broadcast over the sequence
        if x.dim() == 3:
            modulation = modulation[:, None, :]
        scale, shift, gate = modulation.chunk(3, dim=-1)
        return (normed * (1.0 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def gated_residual(x: Tensor, branch: Tensor, gate: Tensor | None) -> Tensor:
    return x + branch if gate is None else x + branch * gate


class GeGLU(nn.Module):
    """Gemma's MLP: down(gelu_tanh(gate(x)) * up(x)), no biases."""

    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class Rotary(nn.Module):
    """RoPE as Gemma: frequencies theta^(-2k/d), the two halves of a head rotated together (rotate_half)."""

    def __init__(self, head_dim: int, theta: float = 10000.0):
        super().__init__()
        inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.int64).float() / head_dim))
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, positions: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """positions (B, L) ints -> cos, sin (B, 1, L, head_dim), broadcastable over heads."""
        freqs = positions[..., None].float() * self.inv_freq.float()
        emb = torch.cat([freqs, freqs], dim=-1)[:, None]
        return emb.cos().to(dtype), emb.sin().to(dtype)


def rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    return x * cos + rotate_half(x) * sin


def attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """Multi-query attention through torch's fused scaled_dot_product_attention: on a GPU its kernels
    need not keep the (L, L) float32 logits per layer for the backward pass, which the explicit matmul +
    softmax did; on one CPU thread the speed is the same (experiments/README.md).

    q (B, H, Lq, D); k, v (B, KV, Lk, D) with H a multiple of KV (query head h reads kv head h // (H / KV));
    mask (B, Lq, Lk) bool, True = may attend. Fully masked rows get a uniform (finite) distribution.
    Returns (B, Lq, H * D).
    """
    B, H, Lq, D = q.shape
    # rows that may attend nowhere (padding) would come out NaN: let them see every key with equal
    # logits (a zero query), the uniform distribution; no branch, so no host sync on a GPU
    nowhere = ~mask.any(dim=-1, keepdim=True)  # (B, Lq, 1)
    mask = mask | nowhere
    q = q.masked_fill(nowhere[:, None], 0.0)
    out = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask[:, None],
                                         enable_gqa=H != k.shape[1])
    return out.transpose(1, 2).reshape(B, Lq, H * D)


class StreamLayer(nn.Module):
    """One stream's weights of one layer: norms, q/k/v/o projections, GeGLU. `cond_dim` -> adaRMS norms."""

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None):
        super().__init__()
        self.cfg = cfg
        if cond_dim is None:
            self.input_norm = RMSNorm(cfg.width, cfg.rms_eps)
            self.post_attn_norm = RMSNorm(cfg.width, cfg.rms_eps)
        else:
            self.input_norm = AdaRMSNorm(cfg.width, cond_dim, cfg.rms_eps)
            self.post_attn_norm = AdaRMSNorm(cfg.width, cond_dim, cfg.rms_eps)
        self.q_proj = nn.Linear(cfg.width, cfg.heads * cfg.head_dim, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.heads * cfg.head_dim, cfg.width, bias=False)
        self.mlp = GeGLU(cfg.width, cfg.mlp_dim)

    def qkv(self, x: Tensor, cond: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """(B, L, W) -> q (B, H, L, D), k, v (B, KV, L, D) and the attention residual's gate."""
        h, gate = self.input_norm(x, cond)
        B, L, _ = x.shape
        q = self.q_proj(h).view(B, L, self.cfg.heads, self.cfg.head_dim).transpose(1, 2)
        k = self.k_proj(h).view(B, L, self.cfg.kv_heads, self.cfg.head_dim).transpose(1, 2)
        v = self.v_proj(h).view(B, L, self.cfg.kv_heads, self.cfg.head_dim).transpose(1, 2)
        return q, k, v, gate

    def finish(self, x: Tensor, attn_out: Tensor, gate: Tensor | None, cond: Tensor | None) -> Tensor:
        """Output projection + residual, then the MLP sub-block."""
        x = gated_residual(x, self.o_proj(attn_out), gate)
        h, gate = self.post_attn_norm(x, cond)
        return gated_residual(x, self.mlp(h), gate)


class JointTransformer(nn.Module):
    """pi0.5's PaliGemma LM (prefix) + action expert (suffix) sharing attention in every layer.

    forward(prefix (B, Lp, W_lm) | None, suffix (B, Ls, W_exp) | None, mask (B, L, Lc + L), positions (B, L),
    cond (B, cond_dim) | None, kv_cache, use_cache) -> (prefix_out, suffix_out, new_cache), where
    L = Lp + Ls are the new tokens (prefix first) and Lc the cached length (0 without a cache). Outputs are
    final-normed. With use_cache the returned cache holds the cached plus the new keys/values; the given
    cache is never modified. pi0.5 inference: prefix alone with use_cache=True, then the suffix alone with
    kv_cache=that cache, once per denoising step.
    """

    def __init__(self, lm: GemmaConfig, expert: GemmaConfig, cond_dim: int):
        super().__init__()
        check_streams_compatible(lm, expert)
        self.lm_cfg, self.expert_cfg, self.cond_dim = lm, expert, cond_dim
        self.lm_embed = nn.Embedding(lm.vocab_size, lm.width)
        self.prefix_layers = nn.ModuleList(StreamLayer(lm) for _ in range(lm.depth))
        self.suffix_layers = nn.ModuleList(StreamLayer(expert, cond_dim) for _ in range(expert.depth))
        self.prefix_norm = RMSNorm(lm.width, lm.rms_eps)
        self.suffix_norm = AdaRMSNorm(expert.width, cond_dim, expert.rms_eps)
        self.rotary = Rotary(lm.head_dim, lm.rope_theta)
        self.gradient_checkpointing = False  # set by the policy from backbone.gradient_checkpointing
        self.apply(_init_weights)

    def embed_tokens(self, ids: Tensor) -> Tensor:
        """Token ids -> LM embeddings scaled by sqrt(width) (Gemma; the constant rounded to the param dtype)."""
        emb = self.lm_embed(ids)
        return emb * torch.tensor(self.lm_cfg.width**0.5, dtype=emb.dtype, device=emb.device)

    def forward(self, prefix: Tensor | None, suffix: Tensor | None, mask: Tensor, positions: Tensor,
                cond: Tensor | None = None, kv_cache: KVCache | None = None,
                use_cache: bool = False) -> tuple[Tensor | None, Tensor | None, KVCache | None]:
        streams = [(x, layers, c) for x, layers, c in ((prefix, self.prefix_layers, None),
                                                       (suffix, self.suffix_layers, cond)) if x is not None]
        if not streams:
            raise ValueError("JointTransformer.forward needs a prefix, a suffix or both")
        B = streams[0][0].shape[0]
        lengths = [x.shape[1] for x, _, _ in streams]
        L = sum(lengths)
        cached = kv_cache[0][0].shape[2] if kv_cache else 0
        self._check_inputs(prefix, suffix, mask, positions, cond, kv_cache, B, L, cached)

        dtype = streams[0][0].dtype
        cos, sin = self.rotary(positions, dtype)
        mask = mask.to(torch.bool)
        xs = [x for x, _, _ in streams]
        new_cache: KVCache = []
        # recompute each layer's activations in the backward pass instead of storing them (training only)
        recompute = self.gradient_checkpointing and self.training and torch.is_grad_enabled()
        for i in range(self.lm_cfg.depth):
            past = kv_cache[i] if kv_cache else None
            if recompute and not use_cache:
                xs = list(torch.utils.checkpoint.checkpoint(
                    lambda *x, i=i, past=past: self._layer(i, streams, lengths, cos, sin, mask, past, x)[0],
                    *xs, use_reentrant=False))
                continue
            xs, kv = self._layer(i, streams, lengths, cos, sin, mask, past, xs)
            if use_cache:
                new_cache.append(kv)

        outs = iter(xs)
        prefix_out = self.prefix_norm(next(outs))[0] if prefix is not None else None
        suffix_out = self.suffix_norm(next(outs), cond)[0] if suffix is not None else None
        return prefix_out, suffix_out, (new_cache if use_cache else None)

    def _layer(self, i, streams, lengths, cos, sin, mask, past, xs):
        """Layer i of both streams: their tokens attend jointly. -> (new xs, this layer's (k, v))."""
        parts = [layers[i].qkv(x, c) for x, (_, layers, c) in zip(xs, streams)]
        q = torch.cat([p[0] for p in parts], dim=2)
        k = torch.cat([p[1] for p in parts], dim=2)
        v = torch.cat([p[2] for p in parts], dim=2)
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        out = attention(q, k, v, mask).split(lengths, dim=1)
        return tuple(layers[i].finish(x, o, p[3], c) for x, o, p, (_, layers, c) in zip(xs, out, parts, streams)), (k, v)

    def _check_inputs(self, prefix, suffix, mask, positions, cond, kv_cache, B, L, cached) -> None:
        if prefix is not None and prefix.shape[-1] != self.lm_cfg.width:
            raise ValueError(f"prefix width {prefix.shape[-1]} != lm.width {self.lm_cfg.width}")
        if suffix is not None and suffix.shape[-1] != self.expert_cfg.width:
            raise ValueError(f"suffix width {suffix.shape[-1]} != expert.width {self.expert_cfg.width}")
        if prefix is not None and suffix is not None and prefix.shape[0] != suffix.shape[0]:
            raise ValueError(f"prefix batch {prefix.shape[0]} != suffix batch {suffix.shape[0]}")
        if tuple(mask.shape) != (B, L, cached + L):
            raise ValueError(f"mask must be (B, L, cached + L) = {(B, L, cached + L)}, got {tuple(mask.shape)}")
        if tuple(positions.shape) != (B, L):
            raise ValueError(f"positions must be (B, L) = {(B, L)}, got {tuple(positions.shape)}")
        if cond is not None and tuple(cond.shape) != (B, self.cond_dim):
            raise ValueError(f"cond must be (B, cond_dim) = {(B, self.cond_dim)}, got {tuple(cond.shape)}")
        if kv_cache is not None and len(kv_cache) != self.lm_cfg.depth:
            raise ValueError(f"kv_cache has {len(kv_cache)} layers, the model {self.lm_cfg.depth}")


def _init_weights(module: nn.Module) -> None:
    # Small normal init for training from scratch; AdaRMSNorm re-zeroes its dense layer (apply visits it last).
    if isinstance(module, (nn.Linear, nn.Embedding)):
        nn.init.normal_(module.weight, std=0.02)
        if getattr(module, "bias", None) is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, AdaRMSNorm):
        module.reset_parameters()
