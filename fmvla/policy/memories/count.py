"""The diagnostic oracle (memory=event_oracle, not a paper row): the simulator's true event count so far as
one one-hot token. Needs `events_so_far` in every observation, which only the simulator has."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from fmvla.modules.memory_encoders import EventCountOracle
from fmvla.policy.memories.base import MemoryKind, OnlineMemory, register


class EventCounts(OnlineMemory):
    def __init__(self, name: str):
        self.name = name
        self.counts: dict[str, int] | None = None

    def observe(self, obs: dict, frames: dict[str, np.ndarray]) -> None:
        if "events_so_far" not in obs:
            raise ValueError(f"memory {self.name}: obs has no 'events_so_far' (the simulator's ground-truth "
                             "event counts, which only the diagnostic oracle reads)")
        self.counts = {str(k): int(v) for k, v in obs["events_so_far"].items()}

    def inputs(self, device: torch.device) -> dict:
        if self.counts is None:
            raise ValueError(f"memory {self.name}: no observation with 'events_so_far' yet")
        return {"events_so_far": {k: torch.tensor([v], device=device) for k, v in self.counts.items()}}


@register
class CountMemory(MemoryKind):
    name = "count"
    histories = ("events",)
    obs_keys = ("events_so_far",)

    def check(self) -> None:
        if self.memory.max_events < 1:
            raise ValueError(f"memory.max_events must be >= 1, got {self.memory.max_events}")

    def item_fields(self) -> set[str]:
        return set()  # every item carries events_so_far

    def build(self, cfg, vae) -> nn.Module:
        return EventCountOracle(self.memory.max_events)

    def encode(self, encoder, batch: dict) -> Tensor:
        return encoder(batch["events_so_far"])

    def online(self, encoder, device) -> OnlineMemory:
        return EventCounts(self.memory.name)
