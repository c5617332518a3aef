"""What a memory variant is: one `MemoryKind` per long-history encoder, and the registry of them.

A kind declares everything the rest of fmvla needs to know about it, so nothing else compares names:
  histories           the `memory.long_history` values it can read ("force", "joint_state", "events")
  item_fields(m)      the Stage-2 dataset fields an item must carry (fmvla.data.vla_dataset.FIELDS)
  build(cfg, vae)     its encoder: an nn.Module with `out_dim` and `num_tokens` (the memory tokens it
                      adds to the suffix, through a zero-init projector the model owns)
  encode(enc, batch)  a training / evaluation batch -> (B, num_tokens, out_dim)
  online(enc)         the online state of one episode (`OnlineMemory`): what the robot-side policy keeps
                      between control steps and how one step advances it
  uses_vae_checkpoint whether it reads a frozen Stage-1 VAE (memory.vae_checkpoint): the data then takes
                      that VAE's normaliser and pre-pad, and the Stage-2 checkpoint carries its weights
  obs_keys            observation keys it needs beyond the robot's own (the oracle's simulator counts)

Register a kind with `@register` under the name `memory.encoder` uses. The kinds in this package register
on import; a kind elsewhere is named by its dotted path (`memory.encoder: my_pkg.my_memory.MyKind`).
The model's other memory options (the state-window token, TA-VLA's force window, pi-MEM's frames) are
features of every variant, not kinds: `fmvla.policy.config.MemoryConfig`.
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
    policy re-plans (batch entries the model's memory branch reads)."""

    def observe(self, obs: dict, frames: dict[str, np.ndarray]) -> None:
        """`frames`: this step's new processed frames of each long history the policy keeps ((n, C), n >= 0)."""

    def inputs(self, device: torch.device) -> dict:
        raise NotImplementedError


class HistoryMemory(OnlineMemory):
    """The online state of an encoder over a processed history: every frame so far, or (encoders with a
    `streaming()` summary, e.g. the frozen VAE and the GRU) a summary advanced frame by frame, so a call
    costs the same at 10 s as at 10 min of history."""

    def __init__(self, encoder: nn.Module, history: str, name: str):
        self.history, self.name = history, name
        self.key = LONG_HISTORY_FIELDS[history]
        self.frames: list[np.ndarray] = []
        self.stream = encoder.streaming() if hasattr(encoder, "streaming") else None
        self.device: torch.device | None = None

    def observe(self, obs: dict, frames: dict[str, np.ndarray]) -> None:
        new = frames.get(self.history)
        if new is None or not len(new):
            return
        self.frames.extend(new)
        if self.stream is not None:
            device = self.device or torch.device("cpu")
            self.stream.append(torch.as_tensor(np.asarray(new), dtype=torch.float32, device=device))

    def inputs(self, device: torch.device) -> dict:
        if not self.frames:
            raise ValueError(f"memory {self.name}: the {self.history} history is still empty")
        if self.stream is not None:
            return {"memory_latent": self.stream.features()[None]}
        x = torch.as_tensor(np.stack(self.frames), dtype=torch.float32, device=device)[None]
        return {self.key: x, f"{self.key}_mask": torch.ones(x.shape[:2], dtype=torch.bool, device=device)}


class MemoryKind:
    name: ClassVar[str]
    histories: ClassVar[tuple[str, ...]] = ("force",)
    uses_vae_checkpoint: ClassVar[bool] = False
    obs_keys: ClassVar[tuple[str, ...]] = ()

    def check(self, m: MemoryConfig) -> None:
        """Raise ValueError for settings this kind cannot run with (beyond its `histories`)."""

    def item_fields(self, m: MemoryConfig) -> set[str]:
        field = LONG_HISTORY_FIELDS.get(m.long_history)
        return {field} if field else set()

    def build(self, cfg: PolicyConfig, vae: nn.Module | None) -> nn.Module:
        raise NotImplementedError

    def encode(self, encoder: nn.Module, batch: dict) -> Tensor:
        """Default: the encoder reads the right-padded history and its mask (True = valid frame)."""
        key = LONG_HISTORY_FIELDS[self.history_of(batch)]
        frames, mask = batch[key], batch[f"{key}_mask"]
        return encoder(frames, mask)

    def online(self, encoder: nn.Module, m: MemoryConfig) -> OnlineMemory:
        return HistoryMemory(encoder, m.long_history, m.name)

    def history_of(self, batch: dict) -> str:
        present = [h for h in self.histories if LONG_HISTORY_FIELDS.get(h) in batch]
        if len(present) != 1:
            raise KeyError(f"memory encoder {self.name}: the batch must hold exactly one of "
                           f"{[LONG_HISTORY_FIELDS.get(h) for h in self.histories]}, it has {sorted(batch)}")
        return present[0]


def register(cls: type[MemoryKind]) -> type[MemoryKind]:
    """Class decorator: make `cls` the kind that `memory.encoder: <cls.name>` selects."""
    if cls.name in _KINDS and _KINDS[cls.name] is not cls:
        raise ValueError(f"memory kind {cls.name!r} is registered twice ({_KINDS[cls.name].__module__} and "
                         f"{cls.__module__})")
    _KINDS[cls.name] = cls
    return cls


def registered() -> list[str]:
    return sorted(_KINDS)


def memory_kind(name: str) -> MemoryKind:
    """The kind `memory.encoder` names: a registered name, or the dotted path of a MemoryKind class."""
    if name in _KINDS:
        return _KINDS[name]()
    if "." in name:
        module, _, attr = name.rpartition(".")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"memory.encoder: {name!r} names no importable class ({type(e).__name__}: {e})") from None
        if not (isinstance(cls, type) and issubclass(cls, MemoryKind)):
            raise ValueError(f"memory.encoder: {name!r} is not a fmvla.policy.memories.MemoryKind subclass")
        return cls()
    raise ValueError(f"memory.encoder: {name!r} is not a memory kind; registered: {['none'] + registered()} "
                     "(or the dotted path of a MemoryKind subclass)")
