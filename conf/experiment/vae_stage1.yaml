# @package _global_
# Stage 1 as the paper: one Force-VAE on the right-wrist wrench histories of all three tasks,
# inverse-frequency task sampling, AdamW (0.9, 0.95), grad-clip 1, peak LR 3e-4 after 1k warm-up
# steps (then constant), batch 512, 100k steps, bf16.     python train.py +experiment=vae_stage1
defaults:
  - override /data: history
  - override /model: force_vae

name: vae_stage1
publish_to: ${paths.force_vae_ckpt}  # the encoder Stage-2 runs read (memory.vae_checkpoint)
stage: stage1
optimized_metric: valid/recon
monitor_mode: min

data:
  stream: wrench
  tasks: [buttons, wipe, cups]
  batch_size: 512

trainer:
  max_steps: 100000
  precision: bf16-mixed
  gradient_clip_val: 1.0
