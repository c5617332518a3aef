"""Small helpers shared across fmvla."""

from __future__ import annotations

import dataclasses


def dataclass_from_dict(cls, cfg: dict | None, where: str):
    """Build dataclass `cls` from a config mapping, naming the config section in any error.

    Lists from YAML become tuples (dataclass defaults use tuples for ranges)."""
    cfg = dict(cfg or {})
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(cfg) - fields
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; valid: {sorted(fields)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
