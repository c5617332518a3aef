# The real pi0.5 sizes (openpi / LeRobot pi05_base): PaliGemma 3B (SigLIP So400m/14 at 224 px + Gemma 2B)
# and the Gemma 300M action expert. Read by fmvla.modules.pi05.config.backbone_preset("pi05").
vision:  # SigLIP So400m/14
  image_size: 224
  patch_size: 14  # -> 256 patch tokens per image
  width: 1152
  depth: 27
  heads: 16
  mlp_dim: 4304
  layer_norm_eps: 1.0e-6
  temporal_every: 4  # pi-MEM (paper App. B): after the spatial attention of every 4th layer
lm:  # Gemma 2B
  width: 2048
  depth: 18
  heads: 8
  kv_heads: 1
  head_dim: 256
  mlp_dim: 16384
  rms_eps: 1.0e-6
  rope_theta: 10000.0
  vocab_size: 257152  # PaliGemma's SentencePiece vocabulary
expert:  # Gemma 300M
  width: 1024
  depth: 18
  heads: 8
  kv_heads: 1
  head_dim: 256
  mlp_dim: 4096
  rms_eps: 1.0e-6
  rope_theta: 10000.0
  vocab_size: 0

# how the backbone starts and trains (fmvla/policy/pretrained.py). The paper fine-tunes pi0.5: give the local
# LeRobot pi05_base weights (model.safetensors or its folder) and PaliGemma's tokenizer.model; nothing downloads.
# Unset (???) refuses to start; backbone.pretrained=null trains from scratch on purpose (with a warning).
pretrained: ???
pretrained_expected: true
tokenizer: null  # path to PaliGemma's SentencePiece tokenizer.model (null: the byte tokenizer, vocab 259)
freeze_vision: false  # LeRobot's freeze_vision_encoder
train_expert_only: false  # LeRobot's train_expert_only: the language model and vision tower stay fixed
gradient_checkpointing: false  # recompute the joint transformer's layers in the backward pass: less activation memory, more compute
