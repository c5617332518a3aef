"""Incremental Force-VAE encoding for a robot whose wrench history grows by a few frames per policy call.

A full `ForceVAE.encode` re-embeds every frame on every call: O(history) MLP work. In eval mode a frame's
token depends only on the frame and its absolute index, so this encoder embeds each frame once and caches,
for every encoder cross-attention block, the K/V projections of its normalised tokens.

* First cross block: its query (norm_q of the learned latents) is a constant in eval mode, so attention is
  kept as an online-softmax accumulator (running max, sum of exp, exp-weighted sum of V): O(new frames).
* Later cross blocks: their queries change every call, so they attend over the cached K/V: K dot products
  per cached frame, no per-frame MLP or projection work.
* The K latents then run the self-attention blocks and heads exactly as the VAE does.

The caches assume frozen weights: call `reset()` after changing any weight or moving the model.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from fmvla.modules.force_vae import Attention, Block, ForceVAE

_MIN_CAPACITY = 64


class _FrameCache:
    """Per-frame tensors (B, H, T, D) in preallocated buffers grown geometrically along T."""

    def __init__(self, batch: int, heads: int, dim: int, dtype: torch.dtype, device: torch.device, limit: int):
        self.shape, self.dtype, self.device, self.limit = (batch, heads, dim), dtype, device, limit
        self.buf = torch.empty(batch, heads, 0, dim, dtype=dtype, device=device)
        self.length = 0

    def _reserve(self, needed: int) -> None:
        if needed <= self.buf.shape[2]:
            return
        # doubling keeps the amortised copy cost O(1) per frame; the cap avoids over-allocating near the limit
        capacity = min(max(needed, 2 * self.buf.shape[2], _MIN_CAPACITY), max(self.limit, needed))
        b, h, d = self.shape
        grown = torch.empty(b, h, capacity, d, dtype=self.dtype, device=self.device)
        grown[:, :, : self.length] = self.buf[:, :, : self.length]
        self.buf = grown

    def extend(self, values: torch.Tensor) -> None:
        n = values.shape[2]
        self._reserve(self.length + n)
        self.buf[:, :, self.length : self.length + n] = values
        self.length += n

    def view(self) -> torch.Tensor:
        return self.buf[:, :, : self.length]


def _split_heads(attn: Attention, t: torch.Tensor) -> torch.Tensor:
    """(B, L, heads * head_dim) -> (B, heads, L, head_dim), as `Attention.forward` splits."""
    b, length, _ = t.shape
    return t.view(b, length, attn.heads, attn.head_dim).transpose(1, 2)


def _merge_heads(t: torch.Tensor) -> torch.Tensor:
    b, h, length, d = t.shape
    return t.transpose(1, 2).reshape(b, length, h * d)


def _finish_block(block: Block, x: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
    """Residual attention output + residual MLP: the rest of `Block.forward` once attention is known."""
    x = x + block.attn.out(_merge_heads(attended))
    return x + block.mlp(block.norm_mlp(x))


class _OnlineSoftmax:
    """Attention of a fixed query over a growing key set, as running (max, sum exp, sum exp * V) per query."""

    def __init__(self, q: torch.Tensor, acc_dtype: torch.dtype):
        self.q = q.to(acc_dtype)  # (B, H, K, D), pre-scaled by 1 / sqrt(D) like SDPA
        b, h, k, d = q.shape
        self.m = torch.full((b, h, k, 1), -math.inf, dtype=acc_dtype, device=q.device)
        self.s = torch.zeros(b, h, k, 1, dtype=acc_dtype, device=q.device)
        self.acc = torch.zeros(b, h, k, d, dtype=acc_dtype, device=q.device)

    def add(self, k: torch.Tensor, v: torch.Tensor) -> None:
        scores = self.q @ k.to(self.q.dtype).transpose(-1, -2)  # (B, H, K, n)
        m_new = torch.maximum(self.m, scores.amax(dim=-1, keepdim=True))
        rescale = torch.exp(self.m - m_new)  # exp(-inf) = 0 on the first add
        weights = torch.exp(scores - m_new)
        self.s = self.s * rescale + weights.sum(dim=-1, keepdim=True)
        self.acc = self.acc * rescale + weights @ v.to(self.q.dtype)
        self.m = m_new

    def value(self) -> torch.Tensor:
        return self.acc / self.s


class StreamingForceEncoder:
    """Posterior of a growing wrench history, equal (eval mode, to float rounding) to a full `vae.encode`.

    Single stream (default): `append((n, C))`, `posterior_mean() -> (K, d_z)`. With `batch_size=B`, B
    independent streams advance in lockstep: `append((B, n, C))`, `posterior_mean() -> (B, K, d_z)`;
    streams of different lengths need one encoder each. Frames are normalised wrench frames (the VAE's
    input); their absolute indices continue from the frames already appended.
    """

    def __init__(self, vae: ForceVAE, batch_size: int | None = None):
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {batch_size}")
        self.vae = vae.eval()  # dropout off: the cached tokens are then exactly what a full encode computes
        self.batch_size = batch_size
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def num_frames(self) -> int:
        return self._num_frames

    @torch.no_grad()
    def reset(self) -> None:
        """Forget the stream (and re-read the weights: the constant first-block query is computed here)."""
        param = self.vae.latents
        self.dtype, self.device = param.dtype, param.device
        self._acc_dtype = torch.promote_types(self.dtype, torch.float32)  # half-precision models: fp32 softmax
        b = self.batch_size or 1
        limit = self.vae.cfg.max_frames
        self._kv = []
        for block in self.vae.enc_cross:
            attn = block.attn
            self._kv.append(tuple(_FrameCache(b, attn.heads, attn.head_dim, self.dtype, self.device, limit)
                                  for _ in range(2)))
        self._tokens = _FrameCache(b, 1, self.vae.cfg.width, self.dtype, self.device, limit)
        self._latents = param.expand(b, -1, -1)
        first = self.vae.enc_cross[0]
        q0 = _split_heads(first.attn, first.attn.q(first.norm_q(self._latents)))
        self._first = _OnlineSoftmax(q0 / math.sqrt(first.attn.head_dim), self._acc_dtype)
        self._num_frames = 0
        self._posterior = None

    @property
    def tokens(self) -> torch.Tensor:
        """Cached frame tokens (B, T, width) (B = 1 for a single stream)."""
        return self._tokens.view()[:, 0]

    def cached_kv(self, block: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Cached K and V of encoder cross block `block`, each (B, heads, T, head_dim)."""
        k, v = self._kv[block]
        return k.view(), v.view()

    # ------------------------------------------------------------------ input
    def _check(self, frames: torch.Tensor) -> torch.Tensor:
        frames = torch.as_tensor(frames)
        want = 2 if self.batch_size is None else 3
        shape_name = "(n, C)" if self.batch_size is None else f"({self.batch_size}, n, C)"
        if frames.dim() != want or (want == 3 and frames.shape[0] != self.batch_size):
            raise ValueError(f"frames must be {shape_name}, got shape {tuple(frames.shape)}")
        if frames.shape[-1] != self.vae.cfg.in_dim:
            raise ValueError(f"frames have {frames.shape[-1]} channels, the Force-VAE expects {self.vae.cfg.in_dim}")
        finite = torch.isfinite(frames).all(dim=-1)
        bad = ~(finite if finite.dim() == 1 else finite.all(dim=0))  # per frame index, over all streams
        if bad.any():
            i = int(bad.nonzero()[0])
            raise ValueError(f"frame {i} of this chunk (stream frame index {self._num_frames + i}) is NaN or inf")
        if self._num_frames + frames.shape[-2] > self.vae.cfg.max_frames:
            raise ValueError(f"stream would hold {self._num_frames + frames.shape[-2]} frames, more than the "
                             f"Force-VAE's max_frames={self.vae.cfg.max_frames}")
        frames = frames.to(device=self.device, dtype=self.dtype)
        return frames if self.batch_size is not None else frames[None]

    def _embed(self, frames: torch.Tensor) -> torch.Tensor:
        """`vae.embed_frames` with the Fourier features cast to the model dtype (they are built in fp32)."""
        b, n, _ = frames.shape
        index = torch.arange(self._num_frames, self._num_frames + n, device=self.device).expand(b, n)
        h = self.vae.input_mlp(frames)
        return self.vae.input_proj(torch.cat([h, self.vae.fourier(index).to(h.dtype)], dim=-1))

    @torch.no_grad()
    def append(self, frames: torch.Tensor) -> None:
        """Add n new frames ((n, C), or (B, n, C) for batched streams); n = 0 is a no-op."""
        if self.vae.training:
            raise RuntimeError("StreamingForceEncoder needs the Force-VAE in eval mode (dropout changes tokens)")
        x = self._check(frames)
        if x.shape[1] == 0:
            return
        tokens = self._embed(x)
        self._tokens.extend(tokens[:, None])
        for block, (k_cache, v_cache) in zip(self.vae.enc_cross, self._kv):
            ctx = block.norm_ctx(tokens)
            k_cache.extend(_split_heads(block.attn, block.attn.k(ctx)))
            v_cache.extend(_split_heads(block.attn, block.attn.v(ctx)))
        k0, v0 = self.cached_kv(0)
        n = x.shape[1]
        self._first.add(k0[:, :, -n:], v0[:, :, -n:])
        self._num_frames += n
        self._posterior = None

    # ------------------------------------------------------------------ output
    def _latent_pass(self) -> torch.Tensor:
        blocks = self.vae.enc_cross
        x = _finish_block(blocks[0], self._latents, self._first.value().to(self.dtype))
        for i in range(1, len(blocks)):
            block = blocks[i]
            q = _split_heads(block.attn, block.attn.q(block.norm_q(x)))
            k, v = self.cached_kv(i)
            x = _finish_block(block, x, F.scaled_dot_product_attention(q, k, v))
        for block in self.vae.enc_self:
            x = block(x)
        return x

    @torch.no_grad()
    def posterior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar), each (K, d_z) (or (B, K, d_z)); cached until the next append."""
        if self._num_frames == 0:
            raise ValueError("the stream is empty: append at least one frame before asking for the posterior")
        if self.vae.training:
            raise RuntimeError("StreamingForceEncoder needs the Force-VAE in eval mode")
        if self._posterior is None:
            x = self._latent_pass()
            stats = torch.einsum("bkw,kwd->bkd", self.vae.enc_norm(x), self.vae.head_w) + self.vae.head_b
            mu, logvar = stats.chunk(2, dim=-1)
            self._posterior = (mu, logvar.clamp(-20.0, 10.0))  # the same clamp as ForceVAE.encode
        mu, logvar = self._posterior
        return (mu[0], logvar[0]) if self.batch_size is None else (mu, logvar)

    def posterior_mean(self) -> torch.Tensor:
        return self.posterior()[0]

    def features(self) -> torch.Tensor:
        """What the memory tokens are built from (the posterior mean): the name every streaming memory
        encoder shares (see fmvla.policy.runtime)."""
        return self.posterior_mean()

    def update(self, frames: torch.Tensor) -> torch.Tensor:
        """append(frames), then posterior_mean()."""
        self.append(frames)
        return self.posterior_mean()
