"""The Stage-2 checkpoint format, as the robot side reads it: no Lightning needed to load a policy.

A Stage-2 checkpoint is a Lightning checkpoint whose `CHECKPOINT_KEY` entry holds everything needed to
rebuild the policy: its config, the backbone config and options, the data facts (normalisers, window),
the frozen VAE's net config and pipeline, the run config, the pre-trained weights' load report and the
SentencePiece tokenizer's bytes (`tokenizer_model`, so the file alone runs the policy). The
weights are the state dict's `policy.*` entries (the VAE's among them). `fmvla.lit.vla_module` writes it;
`fmvla.policy.runtime.load_policy` reads it.
"""

from __future__ import annotations

from fmvla.modules.history_encoder import encoder_from_config, load_history_encoder
from fmvla.modules.pi05.config import backbone_config
from fmvla.policy.config import PolicyConfig
from fmvla.policy.memories import memory_kind
from fmvla.policy.model import VLAPolicy
from fmvla.policy.pretrained import make_tokenizer, split_backbone

CHECKPOINT_KEY = "fmvla_policy"


def build_policy(policy: dict, backbone: dict, vae_pipeline: dict | None = None,
                 vae_net: dict | None = None, tokenizer_model: bytes | None = None) -> VLAPolicy:
    """The policy from its configs. A VAE memory loads its checkpoint, or (from a Stage-2 checkpoint,
    whose state dict holds the VAE weights) is rebuilt from the stored net config and pipeline; a
    SentencePiece tokenizer comes from the checkpoint's copy of it (`tokenizer_model`) when there is one."""
    cfg = PolicyConfig.from_dict(policy)
    arch, opts = split_backbone(backbone)
    vae = None
    kind = memory_kind(cfg.memory)
    if kind is not None and kind.uses_vae_checkpoint:
        if vae_net is not None:  # its weights come with the Stage-2 state dict
            vae = encoder_from_config(vae_net, vae_pipeline, where="vae_net", pipeline_where="vae_pipeline")
        else:
            vae = load_history_encoder(cfg.memory.vae_checkpoint)
    model = VLAPolicy(cfg, backbone_config(arch), vae, tokenizer=make_tokenizer(opts, tokenizer_model))
    model.joint.gradient_checkpointing = opts.gradient_checkpointing
    return model
