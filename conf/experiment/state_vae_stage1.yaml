# @package _global_
# The State-VAE of the paper's state-only ablation: identical architecture and recipe as
# vae_stage1, trained on long 16-d joint-state histories.   python train.py +experiment=state_vae_stage1
defaults:
  - vae_stage1
  - override /model: state_vae

name: state_vae_stage1
publish_to: ${paths.state_vae_ckpt}  # the encoder Stage-2 runs read (memory.vae_checkpoint)

data:
  stream: joint_state
