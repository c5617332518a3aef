"""The pi0.5 backbone as plain nn.Modules: SigLIP vision tower (+ pi-MEM), PaliGemma LM + action expert."""

from fmvla.modules.pi05.config import BackboneConfig, GemmaConfig, VisionConfig, backbone_config, backbone_preset
from fmvla.modules.pi05.gemma import AdaRMSNorm, JointTransformer, KVCache, RMSNorm
from fmvla.modules.pi05.loader import (
    CheckpointMismatchError,
    LoadReport,
    export_pi05_safetensors,
    load_pi05_safetensors,
)
from fmvla.modules.pi05.siglip import VisionTower, temporal_embedding
from fmvla.modules.pi05.tokenizer import ByteTokenizer, SentencePieceTokenizer, WordTokenizer

__all__ = [
    "AdaRMSNorm", "BackboneConfig", "ByteTokenizer", "CheckpointMismatchError", "GemmaConfig", "JointTransformer",
    "KVCache", "LoadReport", "RMSNorm", "SentencePieceTokenizer", "VisionConfig", "VisionTower", "WordTokenizer", "backbone_config",
    "backbone_preset", "export_pi05_safetensors", "load_pi05_safetensors", "temporal_embedding",
]
