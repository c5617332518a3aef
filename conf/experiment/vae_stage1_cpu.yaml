# @package _global_
# CPU preset of Stage 1 (2 cores, <= 15 min): the paper's architecture shape (Perceiver IO, K = 8
# latents of d_z = 96, Fourier positions, free-bits KL), narrower and shallower, a smaller batch,
# a random subset of frames reconstructed per step (an unbiased estimate of the full masked MSE), and a
# pre-pad of up to 300 frames (10 s at 30 Hz: the duration the paper states; its 1000 frames would be
# 33 s and triple the per-step cost here). Per-frame work dominates on CPU (~0.1 ms per frame-token).
# Everything else (pipeline, sampling, loss, optimiser) is the paper's.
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
  batch_size: 16
  steps_per_epoch: 200
  num_workers: 0  # items are cheap to build; a worker process only competes for the 2 cores
  prepad_max: 300
  # batches of similar-length histories (pools of 8 batches sorted by length): padding 44% -> 11% of the
  # encoder's frames, x1.29 steps/s (experiments/bench_vae_length_grouping.py); the items drawn are the same
  length_grouping: 8

trainer:
  # The budget is the 15-min cap (max_time: the run stops, checkpoints and publishes as at max_steps; the
  # LR is constant after warm-up, so stopping on the clock is clean); max_steps is the most worth taking.
  # Measured on buttons (experiments/README.md, Stage 1 on CPU): alone on 2 cores (2 threads) 15 min
  # reach ~5700 steps and draw ~70% of the contacts (valid/event_recon_explained); one thread beside
  # another job ~3000 steps, ~1/3 of the contacts; 8000 steps draw ~3/4
  max_steps: 8000
  max_time: "00:00:15:00"
  precision: 32-true
  accelerator: cpu
