"""What a memory variant is: one `MemoryKind` per long-history encoder, and the registry of them.

A kind declares everything the rest of fmvla needs to know about it, so nothing else compares names:
  histories            the `memory.long_history` values it can read ("force", "joint_state", "events")
  check()              refuse settings it cannot run with
  item_fields()        the Stage-2 dataset fields an item must carry (fmvla.data.vla_dataset.FIELDS)
  build(cfg, vae)      its encoder: an nn.Module with `out_dim` and `num_tokens` (the memory tokens it adds
                       to the suffix, through the zero-init projector the model owns)
  encode(enc, batch)   a training / evaluation batch -> features (B, num_tokens, out_dim)
  online(enc, device)  one episode's online state (`OnlineMemory`): what the robot-side policy keeps
                       between control steps and how a step advances it (the default keeps the frames,
                       or advances the encoder's `streaming()` summary, which must equal `encode`)
  uses_vae_checkpoint  whether it reads a frozen Stage-1 VAE (memory.vae_checkpoint): the data then takes
                       that VAE's normaliser and pre-pad, and the Stage-2 checkpoint carries its weights
  obs_keys             observation keys it needs beyond the robot's own (the oracle's simulator counts)
  shares_history_prefixes  whether encode() serves items that hold prefixes of one history with one pass
                       (the batch's `history_group`; data.items_per_history > 1 needs it)

A kind is bound to the memory config that selected it (`memory_kind(cfg.memory)`). Register one with
`@register` under the name `memory.encoder` uses; the kinds in this package register when it is imported,
and a kind defined elsewhere is named by its dotted path (`memory.encoder: my_pkg.my_memory.MyKind`).
The model's other memory options (the state-window token, TA-VLA's force window, pi-MEM's frames) are
features any variant can switch on, not kinds: see fmvla.policy.config.MemoryConfig.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from fmvla.data.vla_dataset import LONG_HISTORY_FIELDS

if TYPE_CHECKING:
    from fmvla.policy.config import MemoryConfig, PolicyConfig

_KINDS: dict[str, type[MemoryKind]] = {}


class OnlineMemory:
    """One episode's memory state on the robot side: `observe` once per control step, `inputs` when the
    policy re-plans (the batch entries the model's memory branch reads)."""

    def observe(self, obs: dict, frames: dict[str, np.ndarray]) -> None:
        """`frames`: this step's new processed frames of the long history the memory reads ((n, C), n >= 0)."""

    def inputs(self, device: torch.device) -> dict:
        raise NotImplementedError


class HistoryMemory(OnlineMemory):
    """The online state of an encoder over a processed history: every frame so far, or (encoders with a
    `streaming()` summary: the frozen VAE, the GRU) a summary advanced frame by frame, so a call costs
    the same at 10 s as at 10 min of history."""

    def __init__(self, encoder: nn.Module, history: str, name: str, device: torch.device):
        self.history, self.name, self.device = history, name, device
        self.key = LONG_HISTORY_FIELDS[history]
        self.stream = encoder.streaming() if hasattr(encoder, "streaming") else None
        self.frames: list[np.ndarray] = []  # kept only without a stream (the encoder re-reads them all)
        self.seen = 0

    def observe(self, obs: dict, frames: dict[str, np.ndarray]) -> None:
        new = frames.get(self.history)
        if new is None or not len(new):
            return
        self.seen += len(new)
        if self.stream is not None:
            self.stream.append(torch.as_tensor(np.asarray(new), dtype=torch.float32, device=self.device))
        else:
            self.frames.extend(new)

    def inputs(self, device: torch.device) -> dict:
        if not self.seen:
            raise ValueError(f"memory {self.name}: the {self.history} history is still empty")
        if self.stream is not None:
            return {"memory_latent": self.stream.features()[None]}
        x = torch.as_tensor(np.stack(self.frames), dtype=torch.float32, device=device)[None]
        return {self.key: x, f"{self.key}_mask": torch.ones(x.shape[:2], dtype=torch.bool, device=device)}


class MemoryKind:
    """One long-history encoder, bound to the memory config that selected it (`self.memory`)."""

    name: ClassVar[str]
    histories: ClassVar[tuple[str, ...]] = ("force",)
    uses_vae_checkpoint: ClassVar[bool] = False
    # whether encode() reads a batch's `history_group` ids (items holding prefixes of one history, one pass
    # for them all): the kinds that data.items_per_history > 1 may be used with
    shares_history_prefixes: ClassVar[bool] = False
    obs_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, memory: MemoryConfig):
        self.memory = memory

    def check(self) -> None:
        """Raise ValueError for settings this kind cannot run with (its `histories` are checked already)."""

    @property
    def history_key(self) -> str:
        """The item field and batch key of the long history it reads (force, joint_state; a kind over the
        events overrides item_fields, encode and online, as the count oracle does)."""
        return LONG_HISTORY_FIELDS[self.memory.long_history]

    def item_fields(self) -> set[str]:
        return {self.history_key}

    def build(self, cfg: PolicyConfig, vae: nn.Module | None) -> nn.Module:
        raise NotImplementedError

    def encode(self, encoder: nn.Module, batch: dict) -> Tensor:
        """Default: the encoder reads the right-padded history (in its own dtype) and its mask (True = valid).
        An encoder with `streaming()` is run online through that instead (HistoryMemory), so its stream's
        features must equal this encoding of the same frames."""
        frames = batch[self.history_key]
        weight = next(encoder.parameters(), None)
        return encoder(frames.to(weight.dtype) if weight is not None else frames, batch[f"{self.history_key}_mask"])

    def online(self, encoder: nn.Module, device: torch.device) -> OnlineMemory:
        return HistoryMemory(encoder, self.memory.long_history, self.memory.name, device)


def register(cls: type[MemoryKind]) -> type[MemoryKind]:
    """Class decorator: make `cls` the kind that `memory.encoder: <cls.name>` selects."""
    if cls.name in _KINDS and _KINDS[cls.name] is not cls:
        raise ValueError(f"memory kind {cls.name!r} is registered twice ({_KINDS[cls.name].__module__} and "
                         f"{cls.__module__})")
    _KINDS[cls.name] = cls
    return cls


def registered() -> list[str]:
    return sorted(_KINDS)


def kind_class(name: str) -> type[MemoryKind]:
    """The class `memory.encoder` names: a registered name, or the dotted path of a MemoryKind subclass."""
    if name in _KINDS:
        return _KINDS[name]
    if "." in name:
        module, _, attr = name.rpartition(".")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"memory.encoder: {name!r} names no importable class ({type(e).__name__}: {e})") from None
        if not (isinstance(cls, type) and issubclass(cls, MemoryKind)):
            raise ValueError(f"memory.encoder: {name!r} is not a fmvla.policy.memories.MemoryKind subclass")
        return cls
    raise ValueError(f"memory.encoder: {name!r} is not a memory kind; registered: {['none'] + registered()} "
                     "(or the dotted path of a MemoryKind subclass)")


def memory_kind(memory: MemoryConfig) -> MemoryKind | None:
    """The kind of a memory config, bound to it; None for a memory without a long-history encoder."""
    return None if memory.encoder == "none" else kind_class(memory.encoder)(memory)
