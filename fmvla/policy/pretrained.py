"""Starting Stage 2 from a pre-trained pi0.5, as the paper does: the backbone options beside its sizes.

`conf/backbone/*.yaml` hold the architecture (vision, lm, expert) and these options:

    pretrained          local `model.safetensors` (or its folder) in LeRobot's pi05_base layout, or null
    pretrained_expected true for the real pi0.5 sizes: `???` (unset) refuses to start, null warns
    tokenizer           local PaliGemma SentencePiece `tokenizer.model`, null for the byte tokenizer, or
                        `words` (bytes + the sim instructions' words)
    freeze_vision       keep the vision tower (and its projector) fixed (LeRobot's freeze_vision_encoder)
    train_expert_only   also keep the language model fixed: only the action expert, the flow heads and
                        the new memory modules train (LeRobot's train_expert_only)
    gradient_checkpointing  recompute each joint-transformer layer in the backward pass (less memory)

Nothing downloads: every path is a local file. Loading reports what came from the file, what the file
had that was skipped, and which of our weights are new (the memory projectors for the memory rows); the
report and the file's SHA-256 go into the Stage-2 checkpoint.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

from torch import nn

from fmvla.modules.pi05.config import OPTION_KEYS
from fmvla.modules.pi05.loader import load_pi05_safetensors
from fmvla.modules.pi05.tokenizer import ByteTokenizer, SentencePieceTokenizer, WordTokenizer

FLOW_HEADS = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")  # named as in LeRobot's pi05
UNSET = "???"
WEIGHTS_FILE = "model.safetensors"
NEEDED = (f"backbone.pretrained: a local pi0.5 checkpoint in LeRobot's pi05_base layout (the {WEIGHTS_FILE} of "
          "lerobot/pi05_base, or its folder), and backbone.tokenizer: PaliGemma's SentencePiece tokenizer.model; "
          "or backbone.pretrained=null to train from scratch on purpose")


@dataclass(frozen=True)
class BackboneOptions:
    pretrained: str | None = None
    pretrained_expected: bool = False
    tokenizer: str | None = None
    freeze_vision: bool = False
    train_expert_only: bool = False
    gradient_checkpointing: bool = False


def split_backbone(backbone: dict) -> tuple[dict, BackboneOptions]:
    """A backbone config -> (the architecture for backbone_config, its options)."""
    backbone = {k: v for k, v in dict(backbone).items() if k != "_target_"}
    opts = {k: backbone.pop(k) for k in OPTION_KEYS if k in backbone}
    return backbone, BackboneOptions(**opts)


def weights_path(path: str | Path) -> Path:
    """A weights file, or a folder holding model.safetensors; a clear error otherwise."""
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / WEIGHTS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"backbone.pretrained: {path} does not exist; needed: {NEEDED}")
    return path


def make_tokenizer(opts: BackboneOptions, model_proto: bytes | None = None):
    """The byte tokenizer, or the SentencePiece model: from `model_proto` (a checkpoint's copy) if given,
    else from the local file `opts.tokenizer`."""
    if opts.tokenizer == "words":
        return WordTokenizer()
    if model_proto is not None:
        return SentencePieceTokenizer(opts.tokenizer, model_proto=model_proto)
    return SentencePieceTokenizer(Path(opts.tokenizer).expanduser()) if opts.tokenizer else ByteTokenizer()


def check_weights_given(opts: BackboneOptions) -> None:
    """Refuse the real pi0.5 sizes without weights unless null was chosen on purpose (then warn)."""
    if opts.pretrained == UNSET:
        raise ValueError(f"backbone.pretrained is not set; the paper fine-tunes pi0.5, so give {NEEDED}")
    if opts.pretrained is None and opts.pretrained_expected:
        warnings.warn("backbone.pretrained=null: training the pi0.5-size policy from scratch, not fine-tuning "
                      "the pre-trained pi0.5 the paper starts from", stacklevel=2)


def sha256(path: Path, block: int = 1 << 24) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def load_pretrained(policy: nn.Module, path: str | Path) -> dict:
    """Copy a pi05_base checkpoint into the policy's vision tower, joint transformer and flow heads.

    Raises CheckpointMismatchError naming every missing, unexpected or mis-shaped tensor (a checkpoint of
    another size, a wrong file) before anything is copied. Returns the report stored in the checkpoint."""
    path = weights_path(path)
    if policy.vision is None:
        raise ValueError("backbone.pretrained: pi0.5 weights include the vision tower; use obs=rgb with them")
    heads = {name: getattr(policy, name) for name in FLOW_HEADS}
    report = load_pi05_safetensors(path, policy.vision, policy.joint, extra=heads)
    covered = {f"{prefix}.{name}" for prefix, module in
               (("vision", policy.vision), ("joint", policy.joint), *heads.items())
               for name in module.state_dict()}
    new = sorted(name for name in policy.state_dict() if name not in covered and not name.startswith("memory.encoder."))
    return {"path": str(path), "sha256": sha256(path), "loaded": len(report.loaded), "ignored": report.ignored,
            "renamed": len(report.renamed), "new": new}


def apply_freezing(policy: nn.Module, opts: BackboneOptions) -> list[str]:
    """Set requires_grad=False on what the options keep fixed; returns the frozen parameter names."""
    frozen = []
    for name, param in policy.named_parameters():
        vision = name.startswith("vision.")
        lm = name.startswith(("joint.lm_embed.", "joint.prefix_layers.", "joint.prefix_norm."))
        if (vision and (opts.freeze_vision or opts.train_expert_only)) or (lm and opts.train_expert_only):
            param.requires_grad_(False)
            frozen.append(name)
    return frozen


def options_dict(opts: BackboneOptions) -> dict:
    return asdict(opts)
