# @package _global_
# CPU preset of the State-VAE (same sizes as vae_stage1_cpu).   python train.py +experiment=state_vae_stage1_cpu
defaults:
  - vae_stage1_cpu
  - override /model: state_vae

name: state_vae_stage1_cpu

data:
  stream: joint_state
