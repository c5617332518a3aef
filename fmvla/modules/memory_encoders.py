"""Trainable long-history encoders of the paper's architecture ablations, and the zero-init projector.

Both read the same EMA-smoothed, normalised, (in training) noise-pre-padded wrench history as the
Force-VAE, right-padded with a mask (True = valid frame), and are trained end to end with the policy.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fmvla.modules.force_vae import Block, fourier_features


def zero_linear(in_dim: int, out_dim: int) -> nn.Linear:
    """A projector that outputs exactly zero at init, so a new memory branch starts switched off."""
    layer = nn.Linear(in_dim, out_dim)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class GRUHistoryEncoder(nn.Module):
    """Single-layer GRU over the whole history; its final hidden state is the summary: (B, 1, hidden).

    `frames_per_step` k > 1: each recurrent step reads k consecutive frames side by side (input k x in_dim),
    so the recurrence has 1/k as many sequential steps over the same frames. A history whose length is not a
    multiple of k ends with one step on its last frames, zero-filled to k."""

    num_tokens = 1

    def __init__(self, in_dim: int = 6, hidden: int = 256, frames_per_step: int = 1):
        super().__init__()
        if frames_per_step < 1:
            raise ValueError(f"memory.gru_frames_per_step: expected >= 1, got {frames_per_step}")
        self.in_dim, self.frames_per_step = in_dim, frames_per_step
        self.gru = nn.GRU(in_dim * frames_per_step, hidden, num_layers=1, batch_first=True)
        self.out_dim = hidden

    def forward(self, frames: Tensor, mask: Tensor, groups: Tensor | None = None) -> Tensor:
        # Each item's summary is its hidden state at its last valid frame (right padding comes after it).
        # `groups` (B,): items with one id hold prefixes of one history (data.items_per_history), so one
        # pass over the group's longest serves them all, each reading the hidden state at its own length.
        k = self.frames_per_step
        lengths = mask.sum(dim=1).clamp_min(1)  # an empty history reads its first (padding) frame
        if groups is None:
            sequence_of_item = torch.arange(len(lengths), device=lengths.device)
        else:
            _, sequence_of_item = torch.unique(groups, return_inverse=True)
        longest = torch.zeros(int(sequence_of_item.max()) + 1, dtype=lengths.dtype, device=lengths.device)
        longest = longest.scatter_reduce(0, sequence_of_item, lengths, reduce="amax")
        # each sequence's frames are those of its longest item (the first one, when several tie)
        is_longest = lengths == longest[sequence_of_item]
        source = torch.full_like(longest, len(lengths)).scatter_reduce(
            0, sequence_of_item[is_longest], torch.nonzero(is_longest)[:, 0], reduce="amin")
        if groups is not None:
            self._check_prefixes(frames, lengths, sequence_of_item, source)
        full_steps, tail = lengths // k, lengths % k
        hidden = self._states_after(self._stack(frames), full_steps, sequence_of_item, source, longest // k)
        if k > 1 and bool((tail > 0).any()):  # the last, partial step of k frames, zero-filled
            items = torch.nonzero(tail > 0)[:, 0]
            offsets = torch.arange(k, device=frames.device)
            index = (full_steps[items, None] * k + offsets).clamp_max(frames.shape[1] - 1)
            last = frames[items[:, None], index] * (offsets < tail[items, None])[..., None]
            _, stepped = self.gru(last.reshape(len(items), 1, -1), hidden[items][None].contiguous())
            hidden = hidden.index_put((items,), stepped[0])
        return hidden[:, None]

    def _stack(self, frames: Tensor) -> Tensor:
        """(B, T, C) -> (B, ceil(T / k), k C): k consecutive frames per recurrent step."""
        k = self.frames_per_step
        if k == 1:
            return frames
        B, T, C = frames.shape
        frames = F.pad(frames, (0, 0, 0, -T % k))
        return frames.reshape(B, -1, k * C)

    def _states_after(self, steps: Tensor, reads: Tensor, sequence_of_item: Tensor, source: Tensor,
                      sequence_steps: Tensor) -> Tensor:
        """The hidden state (B, hidden) of each item after `reads` steps of its sequence (zeros after none).
        The sequences run longest first, in segments between the distinct read lengths; a sequence leaves the
        batch once its steps end, so the recurrence costs the sum of the lengths, not batch x longest (the
        same function and gradients; on CPU pack_padded_sequence's backward is ~20x slower)."""
        order = torch.argsort(sequence_steps, descending=True, stable=True)
        x, ends = steps[source[order]], sequence_steps[order].tolist()
        position = torch.argsort(order)[sequence_of_item]  # each item's sequence's row in x
        item_reads = reads.tolist()
        unread = [i for i, n in enumerate(item_reads) if n == 0]
        read_items = list(unread)
        pieces = [steps.new_zeros(len(unread), self.out_dim)]
        hidden, start, active = None, 0, sum(n > 0 for n in ends)
        for end in sorted({n for n in item_reads if n > 0}):
            _, hidden = self.gru(x[:active, start:end], hidden)
            here = [i for i, n in enumerate(item_reads) if n == end]  # the items whose steps end here
            read_items += here
            pieces.append(hidden[0, position[here]])
            still = sum(n > end for n in ends)
            hidden, start, active = hidden[:, :still].contiguous(), end, still
        summary = torch.cat(pieces)
        return summary[torch.argsort(torch.tensor(read_items, device=summary.device))]

    @staticmethod
    def _check_prefixes(frames: Tensor, lengths: Tensor, sequence_of_item: Tensor, source: Tensor) -> None:
        valid = torch.arange(frames.shape[1], device=frames.device)[None] < lengths[:, None]
        shared = frames[source[sequence_of_item]]
        if not torch.equal(torch.where(valid[..., None], frames, 0), torch.where(valid[..., None], shared, 0)):
            raise ValueError("GRU memory: items of one history group must hold prefixes of one history "
                             "(history_group in the batch, data.items_per_history)")

    def streaming(self) -> StreamingGRU:
        return StreamingGRU(self)


class StreamingGRU:
    """The GRU summary of one growing history, for the online policy: it carries the hidden state, so a
    call costs only the frames that arrived since the last one (a full re-run costs the whole history).
    `append((n, C))`, `features() -> (1, hidden)`, equal to the encoder on all frames so far. With k frames
    per step, the frames short of a whole step wait, and features() steps them zero-filled without keeping it."""

    def __init__(self, encoder: GRUHistoryEncoder):
        self.encoder = encoder
        self.hidden: Tensor | None = None  # (1, 1, hidden) after the first whole step
        self.pending: Tensor | None = None  # (< k, C): frames not yet in a whole step

    @torch.no_grad()
    def append(self, frames: Tensor) -> None:
        if frames.ndim != 2 or frames.shape[1] != self.encoder.in_dim:
            raise ValueError(f"StreamingGRU.append: frames (n, {self.encoder.in_dim}), got {tuple(frames.shape)}")
        if not len(frames):
            return
        k = self.encoder.frames_per_step
        frames = frames.to(self.encoder.gru.weight_ih_l0.dtype)
        if self.pending is not None:
            frames = torch.cat([self.pending, frames])
        whole = len(frames) // k * k
        if whole:
            _, self.hidden = self.encoder.gru(frames[:whole].reshape(1, -1, k * frames.shape[1]), self.hidden)
        self.pending = frames[whole:] if whole < len(frames) else None

    @torch.no_grad()
    def features(self) -> Tensor:
        if self.hidden is None and self.pending is None:
            raise ValueError("StreamingGRU.features: no frames appended yet")
        if self.pending is None:
            return self.hidden[0]
        k, (n, C) = self.encoder.frames_per_step, self.pending.shape
        last = torch.cat([self.pending, self.pending.new_zeros(k - n, C)]).reshape(1, 1, k * C)
        _, stepped = self.encoder.gru(last, self.hidden)
        return stepped[0]


class EventCountOracle(nn.Module):
    """Diagnostic upper bound, not a paper row: the ground-truth number of task events so far (summed
    over the task's event kinds, clipped to `max_events`) as a one-hot code, (B, 1, max_events + 1).
    A policy with this memory knows exactly what a perfect force memory could tell it, so its success
    rate separates "the memory lacks the count" from "the policy cannot use a memory token"."""

    num_tokens = 1

    def __init__(self, max_events: int = 4):
        super().__init__()
        self.max_events = max_events
        self.out_dim = max_events + 1

    def forward(self, events: dict[str, Tensor]) -> Tensor:
        if not events:
            raise ValueError("memory encoder=count: the batch has no events_so_far (the task records none)")
        # -1 marks an event kind another task in the batch has (vla_collate): it counts as none
        total = sum(v.long().clamp_min(0) for v in events.values())
        return nn.functional.one_hot(total.clamp_max(self.max_events), self.out_dim).float()[:, None]


class QFormerHistoryEncoder(nn.Module):
    """Q learnable queries cross-attending to the frame tokens in `layers` blocks: (B, Q, width).

    Frame tokens are Linear(frame) + Linear(Fourier(absolute index)), like the Force-VAE's input, so the
    two encoders see the history the same way and differ in objective (end-to-end vs. frozen VAE).
    `frames_per_token` k > 1: a token is k consecutive frames side by side (the index its first frame's;
    padding frames inside a token read as zeros), so the queries attend to 1/k as many tokens."""

    def __init__(self, in_dim: int = 6, queries: int = 8, layers: int = 8, heads: int = 8, width: int = 256,
                 max_frames: int = 3000, fourier_bands: int = 32, fourier_max_freq: float = 1500.0,
                 frames_per_token: int = 1):
        super().__init__()
        if frames_per_token < 1:
            raise ValueError(f"memory.qformer_frames_per_token: expected >= 1, got {frames_per_token}")
        self.num_tokens, self.out_dim, self.frames_per_token = queries, width, frames_per_token
        self.max_frames, self.bands, self.max_freq = max_frames, fourier_bands, fourier_max_freq
        self.frame_proj = nn.Linear(in_dim * frames_per_token, width)
        self.pos_proj = nn.Linear(2 * fourier_bands + 1, width)
        self.queries = nn.Parameter(torch.randn(queries, width) * 0.02)
        self.blocks = nn.ModuleList(Block(width, width, heads, width // heads, 4, 0.0) for _ in range(layers))
        self.norm = nn.LayerNorm(width)

    def forward(self, frames: Tensor, mask: Tensor) -> Tensor:
        k = self.frames_per_token
        if k > 1:
            pad = -frames.shape[1] % k
            frames = F.pad(frames * mask[..., None], (0, 0, 0, pad))
            frames = frames.reshape(frames.shape[0], -1, k * frames.shape[2])
            mask = F.pad(mask, (0, pad)).reshape(mask.shape[0], -1, k).any(-1)
        B, T, _ = frames.shape
        index = (torch.arange(T, device=frames.device) * k).expand(B, T)
        pos = fourier_features(index, self.max_frames, self.bands, self.max_freq, "log")
        dtype = self.frame_proj.weight.dtype
        u = torch.cat([frames.to(dtype), pos.to(dtype)], dim=-1)
        keys, centring = self.normalised_input(u)
        x = self.queries.expand(B, -1, -1)
        for block in self.blocks:
            x = x + self.cross_attend(block, block.norm_q(x), keys, centring, mask)
            x = x + block.mlp(block.norm_mlp(x))
        return self.norm(x)

    # A frame token is linear in u = [frame, Fourier(index)] (t = A u + b: frame_proj + pos_proj) and the
    # same in every block; a LayerNorm is a centring (linear), a per-token 1 / sigma and an affine map. So a
    # block's keys are K = M [u / sigma, 1 / sigma] + c, and its values likewise, with M = W_k diag(gamma)
    # [A_c, b_c]. Attention then needs neither: the logits q K^T are (q M) [u / sigma, 1 / sigma]^T plus a
    # constant per query (q c, which the softmax drops), and the values' weighted sum is M applied to the
    # weighted sum of [u / sigma, 1 / sigma]. Every block and head attends to the same narrow (U + 1 wide)
    # keys, so no (B, T, width) key or value is ever formed: the same function and gradients as projecting
    # each block's LayerNorm of the tokens (tested), at a fraction of the cost over a long history.

    def normalised_input(self, u: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """[u / sigma(t), 1 / sigma(t)] per frame, and the centred token map (A_c, b_c): t - mean(t) = A_c u + b_c."""
        a = torch.cat([self.frame_proj.weight, self.pos_proj.weight], dim=1)  # (W, U)
        b = self.frame_proj.bias + self.pos_proj.bias
        a_c, b_c = a - a.mean(0, keepdim=True), b - b.mean()
        # var(t) = |A_c u + b_c|^2 / W, a quadratic form in u
        var = ((u @ (a_c.t() @ a_c)) * u).sum(-1, keepdim=True) + 2 * (u @ (a_c.t() @ b_c))[..., None] + b_c @ b_c
        inv_sigma = torch.rsqrt(var / a.shape[0] + self.blocks[0].norm_ctx.eps)
        return torch.cat([u * inv_sigma, inv_sigma], dim=-1), (a_c, b_c)

    @staticmethod
    def cross_attend(block, q_in: Tensor, keys: Tensor, centring: tuple[Tensor, Tensor], mask: Tensor) -> Tensor:
        """block.attn(q_in, block.norm_ctx(tokens), mask), computed on the narrow keys of `normalised_input`."""
        attn, (a_c, b_c) = block.attn, centring
        B, Q, _ = q_in.shape
        H, hd = attn.heads, attn.head_dim
        gamma, beta = block.norm_ctx.weight, block.norm_ctx.bias

        def folded(proj):  # (H, hd, U + 1): the projection of the normalised token, per head, on the keys
            w = proj.weight * gamma
            return torch.cat([w @ a_c, (w @ b_c)[:, None]], dim=1).view(H, hd, -1)

        q = attn.q(q_in).view(B, Q, H, hd).transpose(1, 2)  # (B, H, Q, hd)
        q_keys = torch.einsum("bhqd,hde->bhqe", q, folded(attn.k)).reshape(B, 1, H * Q, -1)
        narrow = keys[:, None]  # one shared "head": every block's heads attend to the same keys
        mixed = F.scaled_dot_product_attention(q_keys, narrow, narrow, attn_mask=mask[:, None, None, :],
                                               scale=hd ** -0.5).view(B, H, Q, -1)
        out = torch.einsum("bhqe,hde->bhqd", mixed, folded(attn.v))
        out = out + (attn.v.weight @ beta + attn.v.bias).view(1, H, 1, hd)
        return attn.out(out.transpose(1, 2).reshape(B, Q, H * hd))
