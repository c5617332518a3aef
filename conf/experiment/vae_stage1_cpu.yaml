# @package _global_
# CPU preset of Stage 1 (2 cores, <= 15 min): the paper's architecture shape (Perceiver IO, K = 8
# latents of d_z = 96, Fourier positions, free-bits KL), narrower and shallower, a smaller batch,
# and a random subset of frames reconstructed per step (an unbiased estimate of the full masked MSE).
# Everything else (pipeline, pre-pad, sampling, loss, optimiser) is the paper's.
#   python train.py +experiment=vae_stage1_cpu            (data/<task>.hdf5 for the tasks listed)
defaults:
  - vae_stage1

name: vae_stage1_cpu

model:
  net:
    width: 128
    self_blocks: 4
    self_heads: 4
    self_head_dim: 32
    dec_heads: 4
    mlp_ratio: 2
  lr: 1.0e-3
  warmup_steps: 100
  decode_frames: 256

data:
  batch_size: 32
  steps_per_epoch: 200
  num_workers: 1

trainer:
  max_steps: 1500
  precision: 32-true
  accelerator: cpu
