"""Sizes of the pi0.5 backbone: vision tower, language model (prefix stream), action expert (suffix stream).

The numbers of the two presets live in `conf/backbone/{sim,pi05}.yaml` (one source of truth); `sim()` and
`pi05()` read them. `backbone_config(d)` builds a config from any mapping with `vision`/`lm`/`expert` keys,
e.g. Hydra's `cfg.backbone`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

import fmvla.resolvers  # noqa: F401  (conf/backbone/sim.yaml's ${fmvla.tokenizer_vocab:...})
from fmvla.paths import CONF_DIR
from fmvla.utils import dataclass_from_dict

BACKBONE_CONF_DIR = CONF_DIR / "backbone"


def _positive(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int) or value <= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be a positive int, got {value!r}")


@dataclass
class VisionConfig:
    """SigLIP-style ViT. `temporal_every`: pi-MEM temporal attention after layers i with (i+1) % k == 0."""

    image_size: int
    patch_size: int
    width: int
    depth: int
    heads: int
    mlp_dim: int
    layer_norm_eps: float = 1e-6
    temporal_every: int = 4

    def __post_init__(self):
        _positive(self, "image_size", "patch_size", "width", "depth", "heads", "mlp_dim", "temporal_every")
        if self.image_size % self.patch_size:
            raise ValueError(f"VisionConfig.image_size={self.image_size} is not a multiple of "
                             f"patch_size={self.patch_size}")
        if self.width % self.heads:
            raise ValueError(f"VisionConfig.width={self.width} is not divisible by heads={self.heads}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass
class GemmaConfig:
    """One Gemma stream. `vocab_size=0` means no token embedding (the action expert)."""

    width: int
    depth: int
    heads: int
    kv_heads: int
    head_dim: int
    mlp_dim: int
    rms_eps: float = 1e-6
    rope_theta: float = 10000.0
    vocab_size: int = 0

    def __post_init__(self):
        _positive(self, "width", "depth", "heads", "kv_heads", "head_dim", "mlp_dim")
        if self.heads % self.kv_heads:
            raise ValueError(f"GemmaConfig.heads={self.heads} is not a multiple of kv_heads={self.kv_heads}")
        if self.head_dim % 2:
            raise ValueError(f"GemmaConfig.head_dim={self.head_dim} must be even (rotary embeddings)")
        if self.vocab_size < 0:
            raise ValueError(f"GemmaConfig.vocab_size must be >= 0, got {self.vocab_size}")


# Both streams meet in one attention per layer, so these must agree; width and mlp_dim may differ.
SHARED_ATTENTION_FIELDS = ("depth", "heads", "kv_heads", "head_dim", "rope_theta")


def check_streams_compatible(lm: GemmaConfig, expert: GemmaConfig) -> None:
    for name in SHARED_ATTENTION_FIELDS:
        if getattr(lm, name) != getattr(expert, name):
            raise ValueError(f"expert.{name}={getattr(expert, name)!r} must equal lm.{name}={getattr(lm, name)!r}: "
                             "the two streams share one attention per layer")
    if lm.vocab_size <= 0:
        raise ValueError(f"lm.vocab_size must be positive (the token embedding lives there), got {lm.vocab_size}")


@dataclass
class BackboneConfig:
    vision: VisionConfig
    lm: GemmaConfig
    expert: GemmaConfig

    def __post_init__(self):
        check_streams_compatible(self.lm, self.expert)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# how the backbone starts and trains, beside its sizes (fmvla.policy.pretrained reads them)
OPTION_KEYS = ("pretrained", "pretrained_expected", "tokenizer", "freeze_vision", "train_expert_only",
               "gradient_checkpointing")


def backbone_config(d: Mapping | DictConfig, where: str = "backbone") -> BackboneConfig:
    """A BackboneConfig from a mapping {vision: {...}, lm: {...}, expert: {...}} (dict or DictConfig)."""
    if isinstance(d, DictConfig):
        d = OmegaConf.to_container(d, resolve=True)
    d = {k: v for k, v in d.items() if k != "_target_" and k not in OPTION_KEYS}
    unknown = sorted(set(d) - {"vision", "lm", "expert"})
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; expected vision, lm, expert")
    for key in ("vision", "lm", "expert"):
        if key not in d:
            raise ValueError(f"{where}: missing key {key!r}")
    return BackboneConfig(vision=dataclass_from_dict(VisionConfig, d["vision"], f"{where}.vision"),
                          lm=dataclass_from_dict(GemmaConfig, d["lm"], f"{where}.lm"),
                          expert=dataclass_from_dict(GemmaConfig, d["expert"], f"{where}.expert"))


def backbone_preset(name: str) -> BackboneConfig:
    """The preset `conf/backbone/<name>.yaml`."""
    path = BACKBONE_CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in BACKBONE_CONF_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"no backbone preset {name!r}: {path} does not exist (known: {known})")
    return backbone_config(OmegaConf.load(path), where=str(path))


def sim() -> BackboneConfig:
    return backbone_preset("sim")


def pi05() -> BackboneConfig:
    return backbone_preset("pi05")
