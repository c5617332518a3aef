"""The Stage-2 policy: pi0.5 (vision tower + Gemma prefix, adaRMS action expert suffix, flow matching)
with every memory variant of the paper as configuration of this one class.

Prefix (bidirectional):  [view tokens | language tokens | state tokens]
Suffix (bidirectional, attends to the prefix):
    [TA-VLA force-window token]? [H noisy-action tokens] [memory tokens]* [state-window token]?
Actions are read from the H action outputs, which come FIRST (after the optional TA-VLA token);
memory tokens take positions after the actions, so the action tokens keep the RoPE positions they
have without memory. New projectors are zero-initialised.

memory.attention=cached (beyond the paper) keeps the memory/state-window tokens out of the denoising loop:
they attend to the prefix and to each other only and are conditioned on t = 0 whatever the step, so at
inference one expert pass per call puts their keys/values in the prefix's KV cache and the Euler steps
attend to them there.

Batch keys (fmvla.data.vla_dataset.vla_collate): state (B,16), instruction [str], images (B,V,3,H,W) or
the pi-MEM history (B,F,V,3,H,W) | object_state (B,D) or its pi-MEM history (B,F,D), actions (B,H,A) +
action_pad_mask (B,H) for training, force_history(+_mask), state_history(+_mask), state_window (B,taps,16),
wrench_window (B,taps,6), future_wrench (B,H,6).
"""

from __future__ import annotations

import shutil
import warnings

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmvla.modules.flow_matching import euler_sample, interpolate, masked_mse, sample_time, sinusoidal_time_embedding
from fmvla.modules.memory_encoders import zero_linear
from fmvla.modules.pi05.config import BackboneConfig
from fmvla.modules.pi05.gemma import JointTransformer, KVCache
from fmvla.modules.pi05.siglip import VisionTower, temporal_embedding
from fmvla.modules.pi05.tokenizer import ByteTokenizer
from fmvla.policy.config import PolicyConfig
from fmvla.policy.memories import memory_kind
from fmvla.shapes import WRENCH_DIM


class FourierBinEmbedding(nn.Module):
    """Embedding of a discretised value in [-1, 1] as a learned linear map of its bin centre's Fourier
    features (the centre itself + 4 octaves from pi: the finest period is a quarter of the range).
    A free table (nn.Embedding) must learn every bin's meaning separately, which a model trained from
    scratch for a few thousand steps cannot; here neighbouring bins start almost equal."""

    def __init__(self, num_bins: int, width: int, bands: int = 4):
        super().__init__()
        centres = (torch.arange(num_bins, dtype=torch.float32) + 0.5) / num_bins * 2 - 1
        angles = centres[:, None] * torch.pi * 2.0 ** torch.arange(bands, dtype=torch.float32)
        self.register_buffer("features", torch.cat([centres[:, None], angles.sin(), angles.cos()], 1), persistent=False)
        self.proj = nn.Linear(self.features.shape[1], width)

    def forward(self, bins: Tensor) -> Tensor:
        return self.proj(self.features[bins].to(self.proj.weight.dtype))


class FourierFeatures(nn.Module):
    """A low-dim observation (..., D) -> (..., D (1 + 2 bands)): each value, then its sines and cosines
    at `bands` octaves from pi. With inputs normalised to [-1, 1], the finest period is 2 / 2**(bands-1)
    of the range: a few mm of a hand-to-object offset become a feature of order one, where the raw value
    moves by ~0.01 (the spectral bias of networks on low-dim inputs, Tancik et al. 2020)."""

    def __init__(self, bands: int):
        super().__init__()
        self.register_buffer("octaves", torch.pi * 2.0 ** torch.arange(bands, dtype=torch.float32), persistent=False)

    def out_dim(self, dim: int) -> int:
        return dim * (1 + 2 * len(self.octaves))

    def forward(self, x: Tensor) -> Tensor:
        angles = (x[..., None] * self.octaves.to(x.dtype)).flatten(-2)
        return torch.cat([x, angles.sin(), angles.cos()], -1)


class MemoryBranch(nn.Module):
    """Long history -> memory tokens in the expert width: the memory kind's encoder (fmvla.policy.memories)
    and a zero-init projector."""

    def __init__(self, cfg: PolicyConfig, width: int, vae: nn.Module | None):
        super().__init__()
        self.kind = memory_kind(cfg.memory)
        self.encoder = self.kind.build(cfg, vae)
        self.num_tokens = self.encoder.num_tokens
        self.proj = zero_linear(self.encoder.out_dim, width)
        self.noise = float(cfg.memory.latent_noise)

    def features(self, batch: dict) -> Tensor:
        """The memory encoder's output, before the projector."""
        if "memory_latent" in batch:  # the online policy's streaming encoder (VAE, GRU) already summarised the history
            return batch["memory_latent"]
        return self.kind.encode(self.encoder, batch)

    def forward(self, batch: dict) -> Tensor:
        features = self.features(batch).to(self.proj.weight.dtype)
        if self.training and self.noise > 0:  # memory.latent_noise: a training-only regulariser, beyond the paper
            features = features + self.noise * torch.randn_like(features)
        return self.proj(features)


def can_compile(what: str) -> bool:
    """torch.compile needs a C++ compiler on CPU (inductor); without one, warn and stay eager."""
    if torch.cuda.is_available() or shutil.which("g++") or shutil.which("c++"):
        return True
    warnings.warn(f"{what}: no C++ compiler (g++ / c++) on PATH, which torch.compile needs on CPU; running eager",
                  stacklevel=3)
    return False


class VLAPolicy(nn.Module):
    _train_joint = None  # compile_for_training: the joint transformer's compiled forward (False: eager)
    _infer_velocity = None  # compile_for_inference: the denoising step's compiled velocity (False: eager)

    def __init__(self, cfg: PolicyConfig, backbone: BackboneConfig, vae: nn.Module | None = None,
                 tokenizer=None):
        super().__init__()
        self.cfg, self.backbone_cfg = cfg, backbone
        self.tokenizer = tokenizer or ByteTokenizer()
        lm_w, exp_w = backbone.lm.width, backbone.expert.width
        if self.tokenizer.vocab_size > backbone.lm.vocab_size:
            raise ValueError(f"tokenizer vocabulary {self.tokenizer.vocab_size} > backbone.lm.vocab_size "
                             f"{backbone.lm.vocab_size}")
        self.joint = JointTransformer(backbone.lm, backbone.expert, cond_dim=exp_w)
        if cfg.obs == "rgb":
            self.vision = VisionTower(backbone.vision, lm_w)
        else:
            self.vision = None
            self.lowdim_features = FourierFeatures(cfg.lowdim_fourier_bands) if cfg.lowdim_fourier_bands else None
            width = self.lowdim_features.out_dim(cfg.lowdim_dim) if self.lowdim_features is not None else cfg.lowdim_dim
            self.lowdim_proj = nn.Linear(width, lm_w)
        if cfg.state_tokens == "embedding":
            self.state_embed = (nn.Embedding(cfg.state_bins, lm_w) if cfg.state_bin_embedding == "table"
                                else FourierBinEmbedding(cfg.state_bins, lm_w))
            self.state_dim_embed = nn.Parameter(torch.randn(cfg.state_dim, lm_w) * 0.02)
        elif cfg.state_tokens == "continuous":
            self.state_proj = nn.Linear(cfg.state_dim, lm_w)
        # flow-matching heads (pi0.5: action_in_proj, time_mlp_in/out -> adaRMS condition, action_out_proj)
        m = cfg.memory
        self.target_dim = cfg.action_pad_dim + (WRENCH_DIM if m.force_window else 0)
        self.action_in_proj = nn.Linear(self.target_dim, exp_w)
        self.time_mlp_in, self.time_mlp_out = nn.Linear(exp_w, exp_w), nn.Linear(exp_w, exp_w)
        self.action_out_proj = nn.Linear(exp_w, self.target_dim)
        self.memory = MemoryBranch(cfg, exp_w, vae) if m.encoder != "none" else None
        self.state_window_proj = zero_linear(m.state_taps * cfg.state_dim, exp_w) if m.state_window else None
        self.force_window_proj = zero_linear(m.force_taps * WRENCH_DIM, exp_w) if m.force_window else None

    # ----------------------------------------------------------------- prefix
    def _prompts(self, batch: dict) -> list[str]:
        texts = list(batch["instruction"])
        if self.cfg.state_tokens == "text":  # pi0.5's prompt: the discretised state spelled out
            bins = self.discretize_state(batch["state"]).tolist()
            texts = [f"Task: {t}, State: {' '.join(map(str, b))};\nAction: " for t, b in zip(texts, bins)]
        return texts

    def discretize_state(self, state: Tensor) -> Tensor:
        """Normalised state in [-1, 1] -> integer bins 0..state_bins-1 (values outside are clipped)."""
        n = self.cfg.state_bins
        return ((state.clamp(-1, 1) + 1) / 2 * n).long().clamp(0, n - 1)

    def embed_prefix(self, batch: dict, train: bool) -> tuple[Tensor, Tensor]:
        """-> prefix tokens (B, Lp, W_lm), valid mask (B, Lp)."""
        state = batch["state"]
        B, device = state.shape[0], state.device
        tokens, masks = [], []
        if self.vision is not None:
            images = batch["images"]  # (B, V, 3, H, W) or pi-MEM (B, F, V, 3, H, W)
            for v in range(images.shape[-4]):
                view = images[..., v, :, :, :]
                tok = self.vision(view)
                keep = torch.ones(B, dtype=torch.bool, device=device)
                if train and self.cfg.image_dropout > 0:
                    keep = torch.rand(B, device=device) >= self.cfg.image_dropout
                tokens.append(tok)
                masks.append(keep[:, None].expand(-1, tok.shape[1]))
        else:
            lowdim = batch["object_state"].to(self.lowdim_proj.weight.dtype)  # (B, D) or pi-MEM (B, F, D)
            if self.lowdim_features is not None:
                lowdim = self.lowdim_features(lowdim)
            frames = self.cfg.memory.visual_frames
            expected = (B, frames, self.cfg.lowdim_dim) if frames > 1 else (B, self.cfg.lowdim_dim)
            if tuple(batch["object_state"].shape) != expected:
                raise ValueError(f"object_state: expected shape {expected} (memory.visual_frames={frames}), got "
                                 f"{tuple(batch['object_state'].shape)}")
            tok = self.lowdim_proj(lowdim)
            if frames > 1:
                # pi-MEM on low-dim observations: one token per past frame (oldest first) with the vision
                # tower's fixed temporal embedding, zero at the current frame: with F = 1 this is pi0.5's token
                tok = tok + temporal_embedding(tok.shape[1], tok.shape[-1], device, tok.dtype)
            else:
                tok = tok[:, None]
            tokens.append(tok)
            masks.append(torch.ones(B, tok.shape[1], dtype=torch.bool, device=device))
        ids, text_mask = self.tokenizer.encode(self._prompts(batch), self.cfg.max_text_tokens)
        # padded only to the batch's longest prompt: pad tokens are masked and take no position, so the
        # outputs do not change, and a short instruction does not pay attention over max_text_tokens
        longest = max(int(text_mask.sum(1).max()), 1)
        ids, text_mask = ids[:, :longest], text_mask[:, :longest]
        tokens.append(self.joint.embed_tokens(ids.to(device)))
        masks.append(text_mask.to(device))
        if self.cfg.state_tokens == "embedding":
            st = self.state_embed(self.discretize_state(state)) + self.state_dim_embed
            tokens.append(st * self.backbone_cfg.lm.width ** 0.5)
            masks.append(torch.ones(B, st.shape[1], dtype=torch.bool, device=device))
        elif self.cfg.state_tokens == "continuous":
            tokens.append(self.state_proj(state.to(self.state_proj.weight.dtype))[:, None])
            masks.append(torch.ones(B, 1, dtype=torch.bool, device=device))
        dtype = self.joint.lm_embed.weight.dtype
        return torch.cat([t.to(dtype) for t in tokens], dim=1), torch.cat(masks, dim=1)

    # ----------------------------------------------------------------- suffix
    def context_tokens(self, batch: dict) -> tuple[Tensor | None, Tensor | None]:
        """Tokens that do not depend on the noisy actions: (front (B, 1, W) | None, back (B, n, W) | None)."""
        front = back = None
        if self.force_window_proj is not None:
            front = self._project(self.force_window_proj, batch["wrench_window"].flatten(1))[:, None]
        parts = []
        if self.memory is not None:
            parts.append(self.memory(batch))
        if self.state_window_proj is not None:
            parts.append(self._project(self.state_window_proj, batch["state_window"].flatten(1))[:, None])
        if parts:
            back = torch.cat(parts, dim=1)
        return front, back

    @staticmethod
    def _project(layer: nn.Linear, x: Tensor) -> Tensor:
        return layer(x.to(layer.weight.dtype))

    def time_condition(self, t: Tensor) -> Tensor:
        emb = sinusoidal_time_embedding(t, self.backbone_cfg.expert.width).to(self.time_mlp_in.weight.dtype)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))

    def suffix_layout(self, front, back, prefix_mask: Tensor):
        """Suffix positions (B, Ls): actions keep prefix_len + 0..H-1; the TA-VLA token sits just before them
        (it takes the position the first action would have, which shifts the actions by one); memory tokens
        follow the actions."""
        B, H = prefix_mask.shape[0], self.cfg.horizon
        n_front = 0 if front is None else front.shape[1]
        n_back = 0 if back is None else back.shape[1]
        start = prefix_mask.sum(dim=1, keepdim=True)
        offsets = torch.arange(n_front + H + n_back, device=prefix_mask.device)
        return start + offsets[None].expand(B, -1), n_front

    @staticmethod
    def prefix_attention(prefix_mask: Tensor) -> tuple[Tensor, Tensor]:
        """The prefix's own mask (B, Lp, Lp) (bidirectional over valid tokens) and positions (B, Lp)."""
        Lp = prefix_mask.shape[1]
        mask = prefix_mask[:, None, :] & prefix_mask[:, :, None]
        # a padded prefix query row must still see something: let it see itself (its output is unused)
        mask[:, torch.arange(Lp), torch.arange(Lp)] = True
        return mask, (prefix_mask.long().cumsum(1) - 1).clamp_min(0)

    def cache_memory(self, front: Tensor | None, back: Tensor, prefix_mask: Tensor, *, cache: KVCache | None = None,
                     prefix: Tensor | None = None) -> KVCache:
        """memory.attention=cached: one expert pass of the memory/state-window tokens, attending to the valid
        prefix and to each other, conditioned on the clean end of the flow (t = 0) rather than the actions' t,
        so the pass does not depend on the denoising step. They keep the positions `suffix_layout` gives them.
        -> the K/V cache of prefix + memory. Pass the prefix tokens (training: one pass with the prefix) or the
        prefix's cache (inference)."""
        B, n, device = back.shape[0], back.shape[1], back.device
        # t = 0, not cond None: with the adaRMS gates (zero at init, like the actions') the memory tokens start
        # as their inputs and open up as training goes; ungated residuals (cond None) trained to a policy that
        # counted no further than one press (buttons, 3000 steps: experiments/README.md)
        cond = self.time_condition(torch.zeros(B, device=device))
        positions, n_front = self.suffix_layout(front, back, prefix_mask)
        memory_pos = positions[:, n_front + self.cfg.horizon:]
        memory_rows = torch.cat([prefix_mask[:, None, :].expand(B, n, -1),
                                 torch.ones(B, n, n, dtype=torch.bool, device=device)], dim=2)
        back = back.to(self.action_in_proj.weight.dtype)
        if prefix is None:
            _, _, cache = self.joint(None, back, memory_rows, memory_pos, cond=cond, kv_cache=cache, use_cache=True)
        else:
            Lp = prefix_mask.shape[1]
            p_mask, p_pos = self.prefix_attention(prefix_mask)
            mask = torch.cat([torch.cat([p_mask, torch.zeros(B, Lp, n, dtype=torch.bool, device=device)], dim=2),
                              memory_rows], dim=1)
            _, _, cache = self.joint(prefix, back, mask, torch.cat([p_pos, memory_pos], dim=1), cond=cond,
                                     use_cache=True)
        return cache

    def compile_for_training(self) -> bool:
        """Run the joint transformer of training steps (grad on, train mode) through torch.compile; validation
        and inference stay eager. A plain function attribute, not a submodule: state dicts and checkpoints are
        unchanged. Returns whether it is compiled: on CPU, inductor needs a C++ compiler, and without one
        training stays eager (with a warning) rather than failing at its first step."""
        if self._train_joint is None:
            self._train_joint = torch.compile(self.joint.forward) if can_compile("model.compile_training") else False
        return bool(self._train_joint)

    def compile_for_inference(self) -> bool:
        """Run the velocity of every denoising step (`sample_actions`: 10 per chunk) through torch.compile. The
        first chunks pay the compilation, so it is worth it for a rollout of many chunks, not for one call.
        Like `compile_for_training`: checkpoints are unchanged, and without a C++ compiler it stays eager."""
        if self._infer_velocity is None:
            self._infer_velocity = torch.compile(self.velocity) if can_compile("compiled inference") else False
        return bool(self._infer_velocity)

    @property
    def cached_memory(self) -> bool:
        return self.cfg.memory.attention == "cached"

    def velocity(self, x_t: Tensor, t: Tensor, front, back, prefix_mask: Tensor, *, prefix: Tensor | None = None,
                 kv_cache=None) -> Tensor:
        """Predicted velocity (B, H, target_dim) of the noisy chunk x_t at time t. A cache longer than the
        prefix also holds the memory tokens' keys after the prefix's (memory.attention=cached: `back` is None)."""
        B, H = x_t.shape[0], self.cfg.horizon
        tokens = [self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype))]
        if front is not None:
            tokens.insert(0, front.to(tokens[0].dtype))
        if back is not None:
            tokens.append(back.to(tokens[0].dtype))
        suffix = torch.cat(tokens, dim=1)
        Ls, Lp = suffix.shape[1], prefix_mask.shape[1]
        suffix_pos, n_front = self.suffix_layout(front, back, prefix_mask)
        # suffix attends to the valid prefix, any cached memory keys and the whole suffix; prefix only to the prefix
        memory_keys = kv_cache[0][0].shape[2] - Lp if kv_cache else 0
        s_mask = torch.cat([prefix_mask[:, None, :].expand(B, Ls, Lp),
                            torch.ones(B, Ls, memory_keys + Ls, dtype=torch.bool, device=x_t.device)], dim=2)
        cond = self.time_condition(t)
        if kv_cache is not None:
            _, out, _ = self.joint(None, suffix, s_mask, suffix_pos, cond=cond, kv_cache=kv_cache)
        else:
            p_mask, p_pos = self.prefix_attention(prefix_mask)
            p_mask = torch.cat([p_mask, torch.zeros(B, Lp, Ls, dtype=torch.bool, device=x_t.device)], dim=2)
            mask = torch.cat([p_mask, s_mask], dim=1)
            positions = torch.cat([p_pos, suffix_pos], dim=1)
            compiled = self._train_joint and self.training and torch.is_grad_enabled()
            joint = self._train_joint if compiled else self.joint
            _, out, _ = joint(prefix, suffix, mask, positions, cond=cond)
        return self.action_out_proj(out[:, n_front: n_front + H]).float()

    # ----------------------------------------------------------------- training / inference
    def pad_actions(self, actions: Tensor) -> Tensor:
        return F.pad(actions, (0, self.cfg.action_pad_dim - actions.shape[-1]))

    def flow_target(self, batch: dict) -> tuple[Tensor, Tensor]:
        """(B, H, target_dim) clean target and its loss weights (real action dims and steps; TA-VLA force)."""
        actions, step_mask = batch["actions"], batch["action_pad_mask"]
        A, P = actions.shape[-1], self.cfg.action_pad_dim
        target = self.pad_actions(actions)
        weight = torch.zeros(self.target_dim, device=actions.device)
        weight[:A] = 1.0  # padded action dims carry no loss (they stay pure noise, and are dropped at the end)
        if self.cfg.memory.force_window:
            target = torch.cat([target, batch["future_wrench"].to(target.dtype)], dim=-1)
            weight[P:] = self.cfg.memory.force_loss_weight
        return target, step_mask[..., None].to(target.dtype) * weight

    def loss(self, batch: dict, generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        target, weight = self.flow_target(batch)
        B = target.shape[0]
        a, b = self.cfg.time_beta
        t = sample_time(B, alpha=a, beta=b, t_min=self.cfg.time_min, device=target.device, generator=generator)
        noise = torch.randn(target.shape, generator=generator, device=target.device, dtype=target.dtype)
        x_t, u = interpolate(target, noise, t)
        prefix, prefix_mask = self.embed_prefix(batch, train=self.training)
        front, back = self.context_tokens(batch)
        if self.cached_memory:  # the same two passes as inference: prefix + memory, then the suffix over their K/V
            cache = self.cache_memory(front, back, prefix_mask, prefix=prefix)
            v = self.velocity(x_t, t, front, None, prefix_mask, kv_cache=cache)
        else:
            v = self.velocity(x_t, t, front, back, prefix_mask, prefix=prefix)
        err = (v - u).pow(2) * weight
        A, P = self.cfg.action_dim, self.cfg.action_pad_dim
        action_loss = err[..., :A].sum() / weight[..., :A].sum().clamp_min(1.0)
        info = {"action_mse": action_loss.detach()}
        loss = action_loss
        if self.cfg.memory.force_window:  # weighted sum: action 1.0, force force_loss_weight
            w = self.cfg.memory.force_loss_weight
            force_loss = masked_mse(v[..., P:], u[..., P:], weight[..., P:] > 0)
            loss = action_loss + w * force_loss
            info["force_mse"] = force_loss.detach()
        return loss, info

    @torch.no_grad()
    def prefix_cache(self, batch: dict) -> tuple[Tensor, KVCache]:
        """Run the prefix once: (its valid mask (B, Lp), the per-layer K/V cache every denoising step reads)."""
        prefix, prefix_mask = self.embed_prefix(batch, train=False)
        p_mask, positions = self.prefix_attention(prefix_mask)
        _, _, cache = self.joint(prefix, None, p_mask, positions, use_cache=True)
        return prefix_mask, cache

    @torch.no_grad()
    def denoise(self, front: Tensor | None, back: Tensor | None, prefix_mask: Tensor, cache: KVCache, noise: Tensor,
                num_steps: int | None = None) -> Tensor:
        """Euler steps from `noise` (B, H, target_dim) at t = 1 to the normalised chunk (B, H, action_dim).
        memory.attention=cached: `back` None and the cache from `cache_memory`."""

        step = self._infer_velocity or self.velocity

        def velocity(x, t):
            return step(x, t, front, back, prefix_mask, kv_cache=cache)

        x0 = euler_sample(velocity, noise, num_steps or self.cfg.flow_steps)
        return x0[..., : self.cfg.action_dim]

    @torch.no_grad()
    def sample_actions(self, batch: dict, noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        """Normalised action chunk (B, H, action_dim): the prefix runs once into a KV cache, then Euler steps."""
        prefix_mask, cache = self.prefix_cache(batch)
        front, back = self.context_tokens(batch)
        if self.cached_memory:
            cache, back = self.cache_memory(front, back, prefix_mask, cache=cache), None
        if noise is None:
            noise = torch.randn(prefix_mask.shape[0], self.cfg.horizon, self.target_dim, device=prefix_mask.device)
        return self.denoise(front, back, prefix_mask, cache, noise, num_steps)
