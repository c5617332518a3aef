# @package _global_
# The CPU-scale Stage-2 preset (2 cores): every change from the paper recipe is here, nothing else differs.
#   python train.py +experiment=paper/fm_vla task=buttons +preset=sim
defaults:
  - override /backbone: sim  # a small pi0.5 (conf/backbone/sim.yaml) trained from scratch

torch_threads: 1  # measured: a sim-size step runs ~1.6x faster on one thread than on two (less sync)

model:
  lr: 1.0e-3  # from scratch, not fine-tuning a pretrained pi0.5 (buttons, 2k steps: 3e-4 valid 0.057, 1e-3 0.050)
  warmup_steps: 100
  policy:
    # state bins embedded through their Fourier features, not a free table (buttons, 1.5k steps: valid
    # loss 0.079 vs 0.092): nothing is pretrained here, so bin meanings must not be learned one by one
    state_bin_embedding: fourier

data:
  batch_size: 16
  val_batch_size: 32
  steps_per_epoch: 250
  val_items: 128
  num_workers: 1

callbacks:
  weight_ema:  # measured on buttons: see experiments/README.md (Stage-2 CPU recipe)
    _target_: fmvla.lit.weight_ema.ForeachEMAWeightAveraging  # the same EMA, one foreach update per dtype
    decay: 0.995  # ~200-step horizon: a few-thousand-step run needs a short one
    update_starting_at_step: ${model.warmup_steps}

trainer:
  max_steps: 1500
  precision: 32-true
  accelerator: cpu
