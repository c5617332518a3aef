# CPU-scale pi0.5 backbone: same architecture as pi05.yaml, small enough to train from scratch on 2 cores.
# Read by fmvla.modules.pi05.config.backbone_preset("sim"): the one source of these numbers.
vision:  # SigLIP-style ViT
  image_size: 64  # px, square
  patch_size: 16  # -> 16 patch tokens per image
  width: 128
  depth: 4
  heads: 4
  mlp_dim: 256
  layer_norm_eps: 1.0e-6
  temporal_every: 4  # pi-MEM: causal temporal attention after the spatial attention of layers 3, 7, ...
lm:  # PaliGemma's Gemma (the prefix stream)
  width: 128
  depth: 4
  heads: 4
  kv_heads: 1  # multi-query attention, as Gemma 2B
  head_dim: 32
  mlp_dim: 256
  rms_eps: 1.0e-6
  rope_theta: 10000.0
  vocab_size: ${fmvla.tokenizer_vocab:${..tokenizer}}  # bytes: 256 + pad/bos/eos = 259; words: 259 + the sim tasks' words
expert:  # the action expert (the suffix stream): same depth/heads/kv_heads/head_dim as lm, own width
  width: 96
  depth: 4
  heads: 4
  kv_heads: 1
  head_dim: 32
  mlp_dim: 256
  rms_eps: 1.0e-6
  rope_theta: 10000.0
  vocab_size: 0  # the expert has no token embedding

# how the backbone starts and trains (fmvla/policy/pretrained.py): the sim preset trains from scratch
pretrained: null
pretrained_expected: false
tokenizer: null  # null: the byte tokenizer; words: bytes + one token per word of the sim instructions (~5x shorter prompts)
freeze_vision: false
train_expert_only: false
gradient_checkpointing: false  # recompute the joint transformer's layers in the backward pass: less activation memory, more compute
