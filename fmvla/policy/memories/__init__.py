"""The memory variants' long-history encoders, one module each (see base.py for what a kind declares).

Adding a variant: a module here with a `@register`ed MemoryKind, plus conf/memory/<name>.yaml that sets
`encoder: <its name>` (README: "Adding a memory variant")."""

from fmvla.policy.memories import count, gru, qformer, vae  # noqa: F401  (each registers its kind)
from fmvla.policy.memories.base import (
    HistoryMemory,
    MemoryKind,
    OnlineMemory,
    kind_class,
    memory_kind,
    register,
    registered,
)

__all__ = ["HistoryMemory", "MemoryKind", "OnlineMemory", "kind_class", "memory_kind", "register", "registered"]
