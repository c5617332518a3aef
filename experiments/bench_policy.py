"""Cost of the memory variants: training-step time of every Table-1 row and inference latency (Table 3).

train    One AdamW step (forward + backward + step) per Table-1 row at the sim preset, batch 16, random
         weights, relative to `none` with the same observations: obs lowdim for every row (pi_mem: its 5 observations,
         now and 4 past, as prefix tokens, as the CPU presets train it), and pi_mem on rgb (64 px, 3 views) against
         `none` with obs rgb. VAE rows use a random-init paper-architecture
         Force-/State-VAE at the CPU-preset sizes of conf/experiment/vae_stage1_cpu.yaml with a unit normaliser.
         Histories are a fixed 1100 valid frames: 20 s of 30 Hz wrench (600) + the mean of the 0..1000-frame
         noise pre-pad; with --drawn-histories, per-item lengths as training draws them (the right-padded batch of
         a U{0..1000} pre-pad + the history at a uniform step of a 36-s episode, the cups and wipe demos' median;
         mean ~1040, the batch's longest ~1800). Median over rounds in which the rows take turns (a shared
         machine's load hits all);
         a row whose steps used --budget-s sits out the rest once it has 3 (the packed GRU: ~40 s a step).
         --compile also times each row with the joint transformer through torch.compile (model.compile_training),
         in the same rounds, and prints the speed-up; --rows picks memories (none on lowdim is always timed).
latency  One `sample_actions` call (batch 1, 10 Euler steps, KV-cached prefix), obs rgb, 3 views, per variant:
           pi05                  `none`
           fm_vla                what the robot pays: streaming-encoder update with one call's new frames
                                 (2 control steps at 20 Hz = 3 frames at 30 Hz) + latent pass + the policy
                                 call with `memory_latent`
           fm_vla_full_reencode  the naive variant: the policy re-encodes a 60 s history (1800 frames)
           pi_mem_k5 / _k16      pi-MEM with 5 / 16 frames per camera
         The variants share one set of backbone weights (pi-MEM adds no parameters; fm_vae adds its VAE and
         projectors), built on the meta device and materialised with random weights: sim in float32 with the
         CPU-preset VAE, pi05 (real sizes, 224 px) in bfloat16 with the paper-size VAE (kept fp32, see below).
         Mean +- std over rounds in which the variants take turns. `--json` writes the latency rows (variant ids
         as above, plus label, dtype, repeats, threads, num_frames) for fmvla.eval.table.latency_table.

breakdown  The fm_vae overhead from its parts, each timed alone: the prefix (vision + language model into the
         KV cache: the same code, weights and inputs for `none` and fm_vae), the 10 Euler steps without and with
         the K + 1 memory/state-window tokens (back to back in every round, so their difference is paired), and
         the streaming Force-VAE update + latent pass + projections. Overhead = (Euler fm_vae - Euler none +
         encoder) / (prefix + Euler none), median over rounds. It does not subtract two whole calls, so the
         prefix's noise drops out: at pi05 size on CPU a call takes ~10 s with a std of ~0.3 s, too coarse for a
         2% target when whole calls are compared.

    python experiments/bench_policy.py [--part train|latency|breakdown|all] [--presets sim pi05] [--repeats N]
                                       [--variants ...] [--threads 1] [--device cpu|cuda] [--json out.json]
                                       [--quick] [--warmup N] [--budget-s S] [--autocast]
                                       [--rows MEMORY ...] [--compile]

On CUDA every timed call is bracketed by torch.cuda.synchronize(). Inference weights are bf16 on CUDA and for
pi05 (fp32 for sim on CPU); the frozen VAE stays fp32 (its full encode is not bf16-safe). `--autocast` runs fp32
weights under bf16 autocast instead, once fmvla.modules.pi05.gemma.attention is autocast-safe (today its
masked_fill of float32's min overflows the autocast-bf16 logits, on CPU and CUDA alike).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import platform
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from torch import nn

from fmvla.config import memory_config, memory_names, memory_rows
from fmvla.data.vla_dataset import LONG_HISTORY_FIELDS, check_items_per_history
from fmvla.eval.table import ROW_BY_ID
from fmvla.lit.schedules import adamw_with_warmup
from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig
from fmvla.modules.history_encoder import FrozenHistoryEncoder
from fmvla.modules.pi05.config import BackboneConfig, backbone_preset
from fmvla.modules.pi05.gemma import RMSNorm, Rotary
from fmvla.policy.config import MemoryConfig, PolicyConfig
from fmvla.policy.memories import kind_class, memory_kind
from fmvla.policy.model import VLAPolicy
from fmvla.shapes import WRENCH_DIM

HISTORY_RATE = 30.0  # Hz of the processed histories (Stage 1 and Stage 2)
CONTROL_HZ, STEPS_PER_CALL = 20.0, 2
FRAMES_PER_CALL = round(STEPS_PER_CALL / CONTROL_HZ * HISTORY_RATE)  # new history frames per policy call
STATE_DIM, LOWDIM_DIM = 16, 7  # joint state; buttons' object_state (button pose)
INSTRUCTION = "Press the blue button twice."
CPU_VAE_NET = dict(width=128, self_blocks=4, self_heads=4, self_head_dim=32, dec_heads=4, mlp_ratio=2)
TINY_VAE_NET = dict(width=32, self_blocks=1, self_heads=2, self_head_dim=16, enc_cross_head_dim=16, dec_heads=2,
                    latent_dim=8)
TINY_MEMORY = dict(qformer_layers=1, qformer_width=32, qformer_heads=2, gru_hidden=16)



@functools.cache
def memories() -> dict[str, dict]:
    """The Table-1 rows' memories: every conf/memory/*.yaml whose `row` is a Table-1 row (so not the
    diagnostic oracle), composed: name -> MemoryConfig fields (with its `row`)."""
    rows = memory_rows()
    return {name: memory_config(name) for name in memory_names() if rows[name] in ROW_BY_ID}


def train_rows() -> list[tuple[str, str]]:
    """(memory, obs) pairs the training benchmark times: every row on lowdim (pi-MEM's past observations as
    tokens, as the CPU presets train it), pi0.5 and pi-MEM on rgb."""
    lowdim = sorted(((m, "lowdim") for m in memories()), key=lambda row: row[0] != "none")  # pi0.5 first: the base
    return lowdim + [("none", "rgb")] + [(m, "rgb") for m, f in memories().items() if f["visual_frames"] > 1]


PI_MEM_KS = (5, 16)
VARIANTS = ("pi05", "fm_vla", "fm_vla_full_reencode") + tuple(f"pi_mem_k{k}" for k in PI_MEM_KS)
DEFAULT_REPEATS = {"train": 10, "sim": 30, "pi05": 3}
# pi05: no warm-up (a call takes seconds; first-call allocation and kernel set-up are milliseconds)
DEFAULT_WARMUP = {"train": 2, "sim": 2, "pi05": 0}
# breakdown: (rounds of the cheap parts, rounds of the prefix); pi05's prefix alone is ~10 s on this CPU
BREAKDOWN_REPEATS = {"sim": (100, 30), "pi05": (15, 3)}
SLOW_CALL_S = 5.0  # a warm-up call longer than this ends the warm-up of its fn


@dataclass
class Sizes:
    """What --quick shrinks; the defaults are the measurement."""

    batch: int = 16  # the sim preset's Stage-2 batch
    history_frames: int = 1100
    drawn_histories: bool = False  # per-item valid lengths drawn as training's, right-padded (else all valid)
    reencode_frames: int = int(60 * HISTORY_RATE)  # the naive variant's 60 s history
    prepad_max: int = 1000  # --drawn-histories: training's noise pre-pad, U{0..prepad_max} frames
    episode_frames: int = int(36 * HISTORY_RATE)  # --drawn-histories: a 36-s demo's whole history
    items_per_history: int = 1  # --drawn-histories: items sharing one pre-pad and history (data.items_per_history)
    vae_net: dict = field(default_factory=lambda: dict(CPU_VAE_NET))
    memory: dict = field(default_factory=dict)

    @classmethod
    def quick(cls) -> Sizes:
        return cls(batch=2, history_frames=64, reencode_frames=90, prepad_max=30, episode_frames=40,
                   vae_net=dict(TINY_VAE_NET), memory=dict(TINY_MEMORY))

    def history_lengths(self, seed: int = 0) -> torch.Tensor | None:
        """--drawn-histories: each item's valid frames (None: all `history_frames` valid)."""
        if not self.drawn_histories:
            return None
        g = torch.Generator().manual_seed(seed)
        prepads = torch.randint(0, self.prepad_max + 1, (self.batch // self.items_per_history,), generator=g)
        return (prepads.repeat_interleave(self.items_per_history)  # a group's items share their pre-pad
                + torch.randint(1, self.episode_frames + 1, (self.batch,), generator=g))

    def history_groups(self) -> torch.Tensor | None:
        """Each item's history group (items holding prefixes of one history), None when each has its own."""
        if not self.drawn_histories or self.items_per_history == 1:
            return None
        return torch.arange(self.batch // self.items_per_history).repeat_interleave(self.items_per_history)


@dataclass
class TrainRow:
    memory: str
    obs: str
    ms: float
    steps: int
    batch: int = 0
    ratio: float = float("nan")
    compiled: bool = False  # the joint transformer through torch.compile (model.compile_training)
    speedup: float = float("nan")  # compiled: the eager step's ms over this one's

    @property
    def samples_per_s(self) -> float:
        return 1000.0 * self.batch / self.ms

    @property
    def paper_row(self) -> str:
        return memories()[self.memory]["row"]


@dataclass
class LatencyRow:
    variant: str  # the id fmvla.eval.table reads (pi05 is its base)
    label: str
    preset: str
    device: str
    dtype: str
    times_ms: list[float]
    overhead_pct: float = float("nan")
    num_frames: int | None = None

    @property
    def mean_ms(self) -> float:
        return statistics.fmean(self.times_ms)

    @property
    def std_ms(self) -> float:
        return statistics.stdev(self.times_ms) if len(self.times_ms) > 1 else 0.0

    def to_json(self, threads: int) -> dict:
        d = {"variant": self.variant, "preset": self.preset, "device": self.device, "mean_ms": self.mean_ms,
             "std_ms": self.std_ms, "overhead_pct": self.overhead_pct, "label": self.label, "dtype": self.dtype,
             "repeats": len(self.times_ms), "threads": threads}
        if self.num_frames is not None:
            d["num_frames"] = self.num_frames
        return d


# ---------------------------------------------------------------------------------------------- building
def policy_config(memory: str, obs: str, sizes: Sizes, visual_frames: int | None = None,
                  attention: str = "joint") -> PolicyConfig:
    fields = dict(memories()[memory], **sizes.memory)
    if attention != "joint":
        fields["attention"] = attention
    if fields["encoder"] != "none" and kind_class(fields["encoder"]).uses_vae_checkpoint:
        fields["vae_checkpoint"] = "random-init"  # the VAE object is passed in, nothing is loaded
    if visual_frames is not None:
        fields["visual_frames"] = visual_frames
    cams = ("head", "right_wrist", "left_wrist") if obs == "rgb" else ()
    return PolicyConfig.from_dict({"obs": obs, "cameras": cams, "lowdim_dim": LOWDIM_DIM, "state_dim": STATE_DIM,
                                   "memory": fields})


def random_vae(cfg: PolicyConfig, net: dict) -> FrozenHistoryEncoder | None:
    """A random-init Force-VAE (or State-VAE) behind the frozen-encoder interface, with a unit normaliser."""
    m = cfg.memory
    kind = memory_kind(m)
    if kind is None or not kind.uses_vae_checkpoint:
        return None
    force = m.long_history == "force"
    channels = WRENCH_DIM if force else cfg.state_dim
    pipeline = {"stream": "wrench" if force else "joint_state", "arm": "right",
                "in_rate": 100.0 if force else cfg.control_freq, "rate": HISTORY_RATE, "ema_alpha": 0.3,
                "channels": channels, "normalizer": {"q01": [-1.0] * channels, "q99": [1.0] * channels}}
    return FrozenHistoryEncoder(ForceVAE(ForceVAEConfig(in_dim=channels, **net)), pipeline,
                                "force_vae" if force else "state_vae")


POOL_SIZE = 1_000_003  # odd, so the tiling never lines up with a row of a weight matrix


@torch.no_grad()
def init_random_(module: nn.Module, std: float = 0.02, seed: int = 0) -> None:
    """Random weights in place, at the scale of the modules' own init: norms neutral, biases zero, everything
    else N(0, std). The N(0, std) values are one random pool tiled over each tensor: a copy instead of a
    3B-sample RNG pass (~50 s here at pi05 sizes); a call's cost does not depend on the values."""
    pool, offset = {}, 0
    for m in module.modules():
        for name, p in m.named_parameters(recurse=False):
            if isinstance(m, nn.LayerNorm) and name == "weight":
                p.fill_(1.0)
            elif name == "bias" or isinstance(m, RMSNorm):  # RMSNorm scales by (1 + weight)
                p.zero_()
            else:
                key = (p.device, p.dtype)
                if key not in pool:
                    g = torch.Generator().manual_seed(seed)
                    pool[key] = (torch.randn(2 * POOL_SIZE, generator=g) * std).to(device=p.device, dtype=p.dtype)
                flat, src = p.view(-1), pool[key]
                offset = (offset + 104729) % POOL_SIZE  # tensors start at different places of the pool
                for start in range(0, flat.numel(), POOL_SIZE):
                    n = min(POOL_SIZE, flat.numel() - start)
                    flat[start: start + n].copy_(src[offset: offset + n])


def _check_materialised(model: nn.Module, what: str) -> None:
    meta = [n for n, t in list(model.named_parameters()) + list(model.named_buffers()) if t.is_meta]
    if meta:
        raise RuntimeError(f"{what}: tensors left on the meta device: {meta[:5]}")


def build_shared(base: VLAPolicy, cfg: PolicyConfig, backbone: BackboneConfig, vae_net: dict | None,
                 device, dtype) -> VLAPolicy:
    """A variant policy whose shared weights ARE `base`'s tensors; only its own modules get new storage."""
    with torch.device("meta"):
        model = VLAPolicy(cfg, backbone, random_vae(cfg, vae_net) if vae_net is not None else None).to(dtype)
        if model.memory is not None and isinstance(model.memory.encoder, FrozenHistoryEncoder):
            # the frozen VAE stays fp32: ForceVAE.encode concatenates its fp32 Fourier features with the MLP
            # output, which fails in bf16 (the naive re-encode); the policy casts the latent to its dtype
            model.memory.encoder.float()
    missing, unexpected = model.load_state_dict(base.state_dict(keep_vars=True), strict=False, assign=True)
    if unexpected:
        raise RuntimeError(f"{cfg.memory.name}: base weights the variant lacks: {unexpected[:5]}")
    for name in sorted({k.split(".")[0] for k in missing}):  # the variant's own modules (memory, projectors)
        sub = model.get_submodule(name)
        sub.to_empty(device=device)
        init_random_(sub)
    for name, buf in list(model.named_buffers()):  # non-persistent buffers (RoPE frequencies) are not in state_dict
        if buf.is_meta:
            owner, _, leaf = name.rpartition(".")
            model.get_submodule(owner)._buffers[leaf] = base.get_buffer(name)
    _check_materialised(model, cfg.memory.name)
    return model.eval()


def build_base(cfg: PolicyConfig, backbone: BackboneConfig, device, dtype) -> VLAPolicy:
    """`none` on the meta device, then real storage with random weights: no discarded first init (pi05: 3B)."""
    with torch.device("meta"):
        model = VLAPolicy(cfg, backbone).to(dtype)
    model.to_empty(device=device)
    init_random_(model)
    # RoPE frequencies are a computed buffer: take them from a real module instead of the empty storage
    lm = backbone.lm
    model.joint.rotary = Rotary(lm.head_dim, lm.rope_theta).to(device)
    _check_materialised(model, "none")
    return model.eval()


# ---------------------------------------------------------------------------------------------- inputs
def make_batch(B: int, cfg: PolicyConfig, backbone: BackboneConfig, history: int, device, dtype,
               frames: int | None = None, seed: int = 0, lengths: torch.Tensor | None = None,
               groups: torch.Tensor | None = None) -> dict:
    """A synthetic batch with every key any variant reads (images (B, [F,] V, 3, H, W) for obs rgb); `lengths`
    (B,): each item's valid history frames, right-padded to the longest (None: `history` frames, all valid);
    `groups` (B,): items of one group hold prefixes of one history (`history_group`, as HistoryGroupBatchSampler's)."""
    g = torch.Generator().manual_seed(seed)
    H, size = cfg.horizon, backbone.vision.image_size

    def rand(*shape, dt=torch.float32):
        return torch.randn(*shape, generator=g).to(device=device, dtype=dt)

    batch = {"state": (torch.rand(B, STATE_DIM, generator=g) * 2 - 1).to(device),
             "instruction": [INSTRUCTION] * B,
             "actions": rand(B, H, cfg.action_dim),
             "action_pad_mask": torch.ones(B, H, dtype=torch.bool, device=device),
             # the window projectors do not cast their input: give them the model dtype
             "state_window": rand(B, cfg.memory.state_taps, STATE_DIM, dt=dtype),
             "wrench_window": rand(B, cfg.memory.force_taps, WRENCH_DIM, dt=dtype),
             "future_wrench": rand(B, H, WRENCH_DIM)}
    if cfg.obs == "rgb":
        views = len(cfg.cameras)
        shape = (B, views, 3, size, size) if frames is None else (B, frames, views, 3, size, size)
        batch["images"] = (torch.rand(*shape, generator=g) * 2 - 1).to(device)
    else:
        batch["object_state"] = rand(B, cfg.lowdim_dim) if frames is None else rand(B, frames, cfg.lowdim_dim)
    if cfg.memory.long_history in LONG_HISTORY_FIELDS:
        key = LONG_HISTORY_FIELDS[cfg.memory.long_history]
        channels = WRENCH_DIM if cfg.memory.long_history == "force" else STATE_DIM
        lengths = torch.full((B,), history) if lengths is None else lengths
        longest = int(lengths.max())
        batch[key] = rand(B, longest, channels)
        if groups is not None:
            batch[key] = batch[key][groups]  # one history per group: each item's frames are a prefix of it
            batch["history_group"] = groups.to(device)
        batch[f"{key}_mask"] = (torch.arange(longest)[None] < lengths[:, None]).to(device)
    return batch


# ---------------------------------------------------------------------------------------------- timing
@dataclass
class Setup:
    """Where and how everything runs."""

    device: torch.device
    sizes: Sizes
    amp: bool = False  # bf16 autocast over fp32 weights (--autocast)
    quick: bool = False
    budget_s: float | None = None

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if self.amp else contextlib.nullcontext()

    def weights_dtype(self, preset: str) -> torch.dtype:
        """Inference weights: bf16 as pi0.5 is deployed (GPU; pi05 on CPU, whose AMX runs bf16 ~7x faster than
        fp32 here), fp32 for sim on CPU (as it trains); fp32 under autocast, which does the bf16."""
        if self.amp:
            return torch.float32
        return torch.bfloat16 if self.device.type == "cuda" or preset == "pi05" else torch.float32

    def vae_net(self, preset: str) -> dict:
        """sim: the CPU-preset VAE it is trained with; pi05: the paper's Force-VAE ({} = ForceVAEConfig())."""
        return self.sizes.vae_net if preset == "sim" or self.quick else {}

    @property
    def device_name(self) -> str:
        return torch.cuda.get_device_name(self.device) if self.device.type == "cuda" else "cpu"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_ms(fn, device: torch.device) -> float:
    sync(device)  # nothing queued before the start
    start = time.perf_counter()
    fn()
    sync(device)  # the call's kernels are done
    return 1e3 * (time.perf_counter() - start)


def take_turns(fns: dict, repeats: int, warmup: int, device: torch.device, budget_s: float | None = None,
               min_calls: int = 3) -> dict[str, list[float]]:
    """Warm each up, then up to `repeats` rounds, each timing every fn once, in turn: {name: [ms, ...]}.

    A fn whose timed calls have used `budget_s` seconds sits out the remaining rounds once it has `min_calls`
    (the packed-GRU training step takes ~40 s here: three of them say what ten would)."""
    for fn in fns.values():
        for _ in range(warmup):  # first-call allocations and kernel selection are not what a step costs
            start = time.perf_counter()
            fn()
            if time.perf_counter() - start > SLOW_CALL_S:  # nothing left to warm up in a call of seconds
                break
    times = {name: [] for name in fns}
    min_calls = min(min_calls, repeats)
    for _ in range(repeats):
        for name, fn in fns.items():
            done = times[name]
            if budget_s is not None and len(done) >= min_calls and sum(done) >= 1e3 * budget_s:
                continue
            done.append(timed_ms(fn, device))
    return times


# ---------------------------------------------------------------------------------------------- train part
def train_step_fn(memory: str, obs: str, setup: Setup, compiled: bool = False):
    sizes, device = setup.sizes, setup.device
    cfg = policy_config(memory, obs, sizes)
    backbone = backbone_preset("sim")
    torch.manual_seed(0)  # the eager and the compiled copy of a row start from the same weights
    model = VLAPolicy(cfg, backbone, random_vae(cfg, sizes.vae_net)).to(device).train()
    if compiled and not model.compile_for_training():
        raise SystemExit("--compile: torch.compile cannot run here (no C++ compiler on PATH)")
    params = [p for p in model.parameters() if p.requires_grad]  # the frozen VAE has none
    opt = adamw_with_warmup(params, lr=3e-4, weight_decay=1e-10, warmup_steps=0, fused=True)["optimizer"]  # as a sim run's
    frames = cfg.memory.visual_frames if cfg.memory.visual_frames > 1 else None
    batch = make_batch(sizes.batch, cfg, backbone, sizes.history_frames, device, torch.float32, frames,
                       lengths=sizes.history_lengths(), groups=sizes.history_groups())

    def step():
        opt.zero_grad(set_to_none=True)
        with setup.autocast():
            loss, _ = model.loss(batch)
        loss.backward()
        opt.step()

    return step


def selected_rows(memories_wanted: list[str] | None) -> list[tuple[str, str]]:
    rows = train_rows()
    if not memories_wanted:
        return rows
    unknown = sorted(set(memories_wanted) - {m for m, _ in rows})
    if unknown:
        raise SystemExit(f"--rows: unknown memories {unknown}; choose from {sorted({m for m, _ in rows})}")
    wanted = [(m, obs) for m, obs in rows if m in memories_wanted]
    bases = {("none", obs) for _, obs in wanted} | {("none", "lowdim")}  # each obs's reference for the ratios
    return [row for row in rows if row in wanted or row in bases]


def run_train(setup: Setup, repeats: int, warmup: int, rows_wanted: list[str] | None = None,
              compile_too: bool = False) -> list[TrainRow]:
    """Each selected row's step time (`none` on lowdim always: the reference); with compile_too each row also
    compiled, the two taking turns in the same rounds, so their ratio is paired against the machine's load."""
    modes = (False, True) if compile_too else (False,)
    keys = [(m, obs, c) for m, obs in selected_rows(rows_wanted) for c in modes]
    fns = {(m, obs, c): train_step_fn(m, obs, setup, compiled=c) for m, obs, c in keys}
    times = take_turns(fns, repeats, warmup, setup.device, setup.budget_s)
    rows = [TrainRow(m, obs, statistics.median(times[(m, obs, c)]), len(times[(m, obs, c)]), batch=setup.sizes.batch,
                     compiled=c) for m, obs, c in keys]
    base = {(r.obs, r.compiled): r.ms for r in rows if r.memory == "none"}
    eager = {(r.memory, r.obs): r.ms for r in rows if not r.compiled}
    for r in rows:
        r.ratio = r.ms / base.get((r.obs, r.compiled), float("nan"))  # an rgb row picked without none on rgb
        if r.compiled:
            r.speedup = eager[(r.memory, r.obs)] / r.ms
    return rows


def format_train(rows: list[TrainRow]) -> str:
    lines = ["| memory | paper row | obs | steps | ms/step (median) | ratio vs none (same obs) | samples/s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r.memory} | {r.paper_row} | {r.obs} | {r.steps} | {r.ms:.1f} | {r.ratio:.2f}x | {r.samples_per_s:.1f} |"
              for r in rows if not r.compiled]
    compiled = [r for r in rows if r.compiled]
    if compiled:
        lines += ["", "compiled (model.compile_training=true), timed in the same rounds as the eager rows above:", "",
                  "| memory | paper row | obs | steps | ms/step (median) | samples/s | speed-up over eager |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r.memory} | {r.paper_row} | {r.obs} | {r.steps} | {r.ms:.1f} | {r.samples_per_s:.1f} | "
                  f"{r.speedup:.2f}x |" for r in compiled]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- latency part
def streaming_fm_vla(base: VLAPolicy, backbone: BackboneConfig, setup: Setup, preset: str, gen: torch.Generator,
                     calls: int | None):
    """FM-VLA on `base`'s weights as the robot runs it: (model, batch without the history (the stream has it),
    the naive batch with the whole history, the stream already holding the history so far, one call's new
    frames). `calls`: how many stream updates will be made (checked against the VAE's max_frames)."""
    sizes, device = setup.sizes, setup.device
    fm_cfg = policy_config("fm_vae", "rgb", sizes)
    fm = build_shared(base, fm_cfg, backbone, setup.vae_net(preset), device, setup.weights_dtype(preset))
    naive_batch = make_batch(1, fm_cfg, backbone, sizes.reencode_frames, device, setup.weights_dtype(preset))
    fm_batch = {k: v for k, v in naive_batch.items() if k not in ("force_history", "force_history_mask")}
    stream = fm.memory.encoder.streaming()
    stream.append(torch.randn(sizes.reencode_frames, WRENCH_DIM, generator=gen))
    new_frames = torch.randn(FRAMES_PER_CALL, WRENCH_DIM, generator=gen)  # on the host, as a robot's are
    limit = fm.memory.encoder.vae.cfg.max_frames
    if calls is not None and sizes.reencode_frames + calls * FRAMES_PER_CALL > limit:
        raise ValueError(f"{calls} fm_vla calls would grow the stream past the VAE's max_frames={limit}: "
                         f"use fewer --repeats/--warmup")
    return fm, fm_batch, naive_batch, stream, new_frames


def latency_fns(preset: str, setup: Setup, variants=VARIANTS, calls: int | None = None):
    """({variant: zero-arg call, one policy call each}, {variant: (label, pi-MEM frames)}, weights dtype,
    [ms of the streaming update inside each fm_vla call]). `calls`: how many fm_vla calls will be made."""
    sizes, device = setup.sizes, setup.device
    dtype = setup.weights_dtype(preset)
    backbone = backbone_preset(preset)
    none_cfg = policy_config("none", "rgb", sizes)
    base = build_base(none_cfg, backbone, device, dtype)
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(1, none_cfg.horizon, base.target_dim, generator=gen).to(device)

    def call(model, batch):
        def fn():
            with setup.autocast():
                return model.sample_actions(batch, noise=noise)
        return fn

    fns = {"pi05": call(base, make_batch(1, none_cfg, backbone, 0, device, dtype))}  # the reference, always
    info = {"pi05": ("none", None)}
    stream_ms: list[float] = []
    if {"fm_vla", "fm_vla_full_reencode"} & set(variants):
        fm, fm_batch, naive_batch, stream, new_frames = streaming_fm_vla(base, backbone, setup, preset, gen, calls)

        def fm_call():
            start = time.perf_counter()
            with setup.autocast():
                latent = stream.update(new_frames)  # append + latent pass
                sync(device)
                stream_ms.append(1e3 * (time.perf_counter() - start))
                return fm.sample_actions({**fm_batch, "memory_latent": latent[None]}, noise=noise)

        if "fm_vla" in variants:
            fns["fm_vla"], info["fm_vla"] = fm_call, (f"fm_vae (stream +{FRAMES_PER_CALL} frames)", None)
        if "fm_vla_full_reencode" in variants:
            fns["fm_vla_full_reencode"] = call(fm, naive_batch)
            info["fm_vla_full_reencode"] = (f"fm_vae (full re-encode {sizes.reencode_frames / HISTORY_RATE:g} s)",
                                            None)
    for k in PI_MEM_KS:
        if f"pi_mem_k{k}" not in variants:
            continue
        cfg = policy_config("pi_mem", "rgb", sizes, visual_frames=k)
        model = build_shared(base, cfg, backbone, None, device, dtype)  # pi-MEM adds no parameters
        fns[f"pi_mem_k{k}"] = call(model, make_batch(1, cfg, backbone, 0, device, dtype, frames=k))
        info[f"pi_mem_k{k}"] = (f"pi_mem K={k}", k)
    return fns, info, dtype, stream_ms


def run_latency(preset: str, setup: Setup, repeats: int, warmup: int,
                variants=VARIANTS) -> tuple[list[LatencyRow], list[float]]:
    """The rows (pi05 = none first) and the streaming-update ms of the timed fm_vla calls."""
    torch.manual_seed(0)
    start = time.perf_counter()
    fns, info, dtype, stream_ms = latency_fns(preset, setup, variants, calls=warmup + repeats)
    print(f"[{preset}] built in {time.perf_counter() - start:.1f} s")
    times = take_turns(fns, repeats, warmup, setup.device, setup.budget_s)
    stream_ms = stream_ms[-len(times["fm_vla"]):] if "fm_vla" in fns else []  # the timed calls, not the warm-up
    dt = {torch.float32: "fp32", torch.bfloat16: "bf16"}.get(dtype, str(dtype)) + " + autocast" * setup.amp
    rows = [LatencyRow(v, info[v][0], preset, setup.device_name, dt, times[v], num_frames=info[v][1]) for v in fns]
    base = rows[0].mean_ms
    for r in rows:
        r.overhead_pct = 100.0 * (r.mean_ms - base) / base
    return rows, stream_ms


def format_latency(rows: list[LatencyRow]) -> str:
    lines = ["| preset | variant | device | dtype | calls | mean ms | std ms | median ms | overhead vs none |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        over = "—" if r.variant == "pi05" else f"{r.overhead_pct:+.1f}%"
        lines.append(f"| {r.preset} | {r.label} | {r.device} | {r.dtype} | {len(r.times_ms)} | {r.mean_ms:.1f} | "
                     f"{r.std_ms:.1f} | {statistics.median(r.times_ms):.1f} | {over} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- breakdown part
@dataclass
class Breakdown:
    """FM-VLA's inference overhead from its parts, each timed alone (`none` and fm_vae share the prefix code
    and weights, so the difference of two whole calls is only these parts, without the prefix's noise)."""

    preset: str
    # ms per call: prefix, denoise_none; per layout (joint = the paper's, cached = memory.attention=cached):
    # denoise_<layout> (10 Euler steps), memory_<layout> (stream update + latent pass + projections [+ the
    # cached layout's one expert pass of the memory tokens])
    pieces: dict[str, list[float]]
    action_tokens: int  # none's suffix
    extra_tokens: int  # what fm_vae appends to it (K memory tokens + the state window)

    def median(self, piece: str) -> float:
        return statistics.median(self.pieces[piece])

    @property
    def none_ms(self) -> float:
        return self.median("prefix") + self.median("denoise_none")

    @property
    def layouts(self) -> list[str]:
        return [k.removeprefix("denoise_") for k in self.pieces if k.startswith("denoise_") and k != "denoise_none"]

    def per_round_pct(self, layout: str = "joint") -> tuple[list[float], list[float]]:
        """(Euler-step share, memory-encoding share) of each timed round, % of a `none` call: the denoising
        loops of a round ran back to back, so their difference is paired."""
        p = self.pieces
        tokens = [100 * (f - n) / self.none_ms for f, n in zip(p[f"denoise_{layout}"], p["denoise_none"])]
        memory = [100 * m / self.none_ms for m in p[f"memory_{layout}"]]
        return tokens, memory

    def summary(self) -> dict:
        out = {"preset": self.preset, "none_ms": self.none_ms, **{f"{k}_ms": self.median(k) for k in self.pieces}}
        for layout in self.layouts:
            tokens, memory = self.per_round_pct(layout)
            total = [a + b for a, b in zip(tokens, memory)]
            out[layout] = {"euler_pct": statistics.median(tokens), "memory_pct": statistics.median(memory),
                           "overhead_pct": statistics.median(total), "overhead_pct_p10_p90": _p10_p90(total)}
        return out


def _p10_p90(xs: list[float]) -> tuple[float, float]:
    if len(xs) < 2:
        return xs[0], xs[0]
    q = statistics.quantiles(xs, n=10, method="inclusive")
    return q[0], q[-1]


def run_breakdown(preset: str, setup: Setup, repeats: int, prefix_repeats: int, warmup: int) -> Breakdown:
    torch.manual_seed(0)
    backbone, dtype, device = backbone_preset(preset), setup.weights_dtype(preset), setup.device
    none_cfg = policy_config("none", "rgb", setup.sizes)
    base = build_base(none_cfg, backbone, device, dtype)
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(1, none_cfg.horizon, base.target_dim, generator=gen).to(device)
    # both layouts' memory pieces advance the one stream: 2 updates per round
    fm, fm_batch, _, stream, new_frames = streaming_fm_vla(base, backbone, setup, preset, gen,
                                                           2 * (warmup + repeats) + 1)
    cached_cfg = policy_config("fm_vae", "rgb", setup.sizes, attention="cached")
    cached = build_shared(fm, cached_cfg, backbone, setup.vae_net(preset), device, dtype)  # fm's weights, all
    with torch.no_grad(), setup.autocast():
        prefix_mask, cache = base.prefix_cache(fm_batch)  # the same prefix (weights, inputs) for every model
        front, back = fm.context_tokens({**fm_batch, "memory_latent": stream.posterior_mean()[None]})
        memory_cache = cached.cache_memory(None, back, prefix_mask, cache=cache)
    assert front is None and back.shape[1] == fm.memory.num_tokens + 1  # K memory tokens + the state window

    def timed(fn):
        def run():
            with torch.no_grad(), setup.autocast():
                fn()
        return run

    def memory_tokens(model):  # one call's new frames into the stream, latent pass, projections to memory tokens
        return model.context_tokens({**fm_batch, "memory_latent": stream.update(new_frames)[None]})[1]

    pieces = take_turns({"prefix": timed(lambda: base.prefix_cache(fm_batch))}, prefix_repeats, min(warmup, 1),
                        device, setup.budget_s)
    pieces |= take_turns({
        "denoise_none": timed(lambda: base.denoise(None, None, prefix_mask, cache, noise)),
        "denoise_joint": timed(lambda: fm.denoise(None, back, prefix_mask, cache, noise)),
        "memory_joint": timed(lambda: memory_tokens(fm)),
        "denoise_cached": timed(lambda: cached.denoise(None, None, prefix_mask, memory_cache, noise)),
        "memory_cached": timed(lambda: cached.cache_memory(None, memory_tokens(cached), prefix_mask, cache=cache)),
    }, repeats, warmup, device)
    return Breakdown(preset, pieces, none_cfg.horizon, back.shape[1])


def format_breakdown(b: Breakdown, setup: Setup) -> str:
    s = b.summary()
    n = {k: len(v) for k, v in b.pieces.items()}
    stream = f"streaming Force-VAE (+{FRAMES_PER_CALL} frames onto {setup.sizes.reencode_frames}) + latent pass"
    rows = [
        ("prefix (vision + language model, into the KV cache)", "prefix"),
        (f"10 Euler steps, none ({b.action_tokens} suffix tokens)", "denoise_none"),
        (f"10 Euler steps, fm_vae joint ({b.action_tokens} + {b.extra_tokens} memory/state-window tokens)",
         "denoise_joint"),
        (f"fm_vae joint: {stream} + projections", "memory_joint"),
        (f"10 Euler steps, fm_vae cached ({b.action_tokens} tokens + {b.extra_tokens} cached keys)", "denoise_cached"),
        (f"fm_vae cached: {stream} + projections + one expert pass of the {b.extra_tokens} tokens", "memory_cached"),
    ]
    lines = ["| part | calls | median ms |", "| --- | --- | --- |"]
    lines += [f"| {label} | {n[key]} | {s[key + '_ms']:.2f} |" for label, key in rows if key in b.pieces]
    lines.append("")
    names = {"joint": "fm_vae (the paper's joint suffix)", "cached": "fm_vae with memory.attention=cached"}
    for layout in b.layouts:
        o = s[layout]
        lo, hi = o["overhead_pct_p10_p90"]
        lines.append(f"{names[layout]} vs a none call ({s['none_ms']:.1f} ms = prefix + none's Euler steps): "
                     f"**{o['overhead_pct']:+.1f}%** (rounds p10..p90 {lo:+.1f}..{hi:+.1f}%) = Euler steps "
                     f"{o['euler_pct']:+.1f}% + memory encoding {o['memory_pct']:+.1f}%")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("train", "latency", "breakdown", "all"), default="all")
    p.add_argument("--presets", nargs="+", choices=("sim", "pi05"), default=["sim"],
                   help="latency and breakdown presets")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS),
                   help="latency variants (pi05 = none, the reference, is always timed)")
    p.add_argument("--repeats", type=int, default=None, help=f"timed rounds (default: {DEFAULT_REPEATS})")
    p.add_argument("--warmup", type=int, default=None,
                   help=f"untimed calls of each row/variant first (default: {DEFAULT_WARMUP})")
    p.add_argument("--budget-s", type=float, default=60.0,
                   help="timed seconds per row/variant after which it sits out further rounds (>= 3 calls)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch.set_num_threads (1: on a shared 2-core machine, 2 threads ran pi05 4x slower)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--autocast", action="store_true",
                   help="fp32 weights under bf16 autocast (default: bf16 weights on CUDA and for pi05, else fp32). "
                        "Fails today: gemma.attention fills autocast-bf16 logits with float32's min")
    p.add_argument("--json", type=Path, default=None, help="write the latency rows here (fmvla.eval.table)")
    p.add_argument("--quick", action="store_true", help="tiny histories/encoders, batch 2, 2 rounds; sim only")
    p.add_argument("--rows", nargs="+", default=None, metavar="MEMORY",
                   help="train part: only these memories (conf/memory names; none on lowdim is always timed)")
    p.add_argument("--drawn-histories", action="store_true",
                   help="train part: per-item history lengths as training draws them, right-padded (default: "
                        "every item 1100 valid frames)")
    p.add_argument("--items-per-history", type=int, default=1, metavar="G",
                   help="train part, with --drawn-histories: G items of a batch share one pre-pad and history "
                        "(data.items_per_history; only the GRU reads it, the other rows see the lengths only)")
    p.add_argument("--memory-set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="train part: memory settings for every row that reads them, e.g. gru_frames_per_step=3 "
                        "qformer_frames_per_token=3 (conf/memory/none.yaml's keys)")
    p.add_argument("--compile", action="store_true",
                   help="train part: also time each row compiled (model.compile_training), in the same rounds")
    return p.parse_args(argv)


def parse_memory_settings(pairs: list[str]) -> dict:
    """--memory-set KEY=VALUE ... -> {key: value} (values as YAML reads them), checked against MemoryConfig."""
    known = {f.name for f in dataclasses.fields(MemoryConfig)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known:
            raise SystemExit(f"--memory-set {pair!r}: expected KEY=VALUE with KEY one of {sorted(known)}")
        out[key] = yaml.safe_load(value)
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    # as training and evaluation do (fmvla.training): without it a GRU's backward over a long history
    # runs on subnormal gradients and times ~2.5x its real cost
    torch.set_flush_denormal(True)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device visible to torch")
    sizes = Sizes.quick() if args.quick else Sizes()
    sizes.drawn_histories = args.drawn_histories
    if args.items_per_history != 1 and not args.drawn_histories:
        raise SystemExit("--items-per-history: needs --drawn-histories (groups share a drawn pre-pad)")
    try:
        check_items_per_history(args.items_per_history, sizes.batch)
    except ValueError as e:
        raise SystemExit(f"--items-per-history: {e}") from None
    sizes.items_per_history = args.items_per_history
    memory_settings = parse_memory_settings(args.memory_set)
    sizes.memory.update(memory_settings)
    setup = Setup(device, sizes, amp=args.autocast, quick=args.quick, budget_s=args.budget_s)

    def repeats(key: str) -> int:
        return args.repeats or (2 if args.quick else DEFAULT_REPEATS[key])

    def warmup(key: str) -> int:
        return args.warmup if args.warmup is not None else (1 if args.quick else DEFAULT_WARMUP[key])

    presets = list(dict.fromkeys(args.presets))
    if args.quick and "pi05" in presets:  # 3B parameters are not a smoke test
        print("--quick: the pi05 preset is skipped")
        presets.remove("pi05")
    print(f"machine: {platform.platform()} ({platform.processor() or platform.machine()}), "
          f"python {platform.python_version()}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"device {setup.device_name}")
    out = {"train": [], "latency": [], "stream_ms": {}, "breakdown": {}}
    if args.part in ("train", "all"):
        start = time.perf_counter()
        out["train"] = run_train(setup, repeats("train"), warmup("train"), args.rows, args.compile)
        lengths = sizes.history_lengths()
        print(f"\ntraining step (forward + backward + AdamW), sim preset, fp32{' + bf16 autocast' * setup.amp}, "
              f"batch {sizes.batch}, "
              + (f"histories drawn as training's (valid frames mean {float(lengths.float().mean()):.0f}, "
                 f"longest {int(lengths.max())}, {sizes.items_per_history} item(s) per history), "
                 if lengths is not None
                 else f"{sizes.history_frames}-frame histories, ")
              + (f"memory settings {memory_settings}, " if memory_settings else "")
              + f"median of up to {repeats('train')} rounds (a row sits out "
              f"once its steps took {args.budget_s:g} s) after {warmup('train')} warm-up steps "
              f"({time.perf_counter() - start:.0f} s)")
        print(format_train(out["train"]))
    if args.part in ("latency", "all"):
        for preset in presets:
            start = time.perf_counter()
            rows, stream_ms = run_latency(preset, setup, repeats(preset), warmup(preset), args.variants)
            out["latency"] += rows
            out["stream_ms"][preset] = stream_ms
            print(f"\ninference latency, preset {preset}: batch 1, 10 Euler steps, KV-cached prefix, obs rgb "
                  f"{backbone_preset(preset).vision.image_size} px 3 views, mean ± std of up to {repeats(preset)} "
                  f"rounds after {warmup(preset)} warm-up call(s) ({time.perf_counter() - start:.0f} s)")
            print(format_latency(rows))
            if stream_ms:
                print(f"fm_vae: of each call, the streaming update (+{FRAMES_PER_CALL} frames onto a "
                      f"{sizes.reencode_frames}-frame stream) + latent pass took {statistics.fmean(stream_ms):.2f} "
                      f"± {statistics.stdev(stream_ms) if len(stream_ms) > 1 else 0.0:.2f} ms")
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps([r.to_json(args.threads) for r in out["latency"]], indent=1) + "\n")
            print(f"wrote {args.json}")
    if args.part in ("breakdown", "all"):
        for preset in presets:
            start = time.perf_counter()
            rounds, prefix_rounds = (2, 2) if args.quick else BREAKDOWN_REPEATS[preset]
            rounds = args.repeats or rounds
            b = run_breakdown(preset, setup, rounds, min(prefix_rounds, rounds), warmup(preset) or 1)
            out["breakdown"][preset] = b
            print(f"\nfm_vae overhead by part, preset {preset}: batch 1, obs rgb 3 views, medians, the parts taking "
                  f"turns ({time.perf_counter() - start:.0f} s)")
            print(format_breakdown(b, setup))
    return out


if __name__ == "__main__":
    main()
