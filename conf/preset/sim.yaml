# @package _global_
# The CPU-scale Stage-2 preset (2 cores): every change from the paper recipe is here, nothing else differs.
#   python train.py +experiment=paper/fm_vla task=buttons +preset=sim
defaults:
  - override /backbone: sim  # a small pi0.5 (conf/backbone/sim.yaml) trained from scratch

torch_threads: 1  # measured: a sim-size step runs ~1.6x faster on one thread than on two (less sync)

model:
  lr: 3.0e-4  # from scratch, not fine-tuning a pretrained pi0.5
  warmup_steps: 100

data:
  batch_size: 16
  val_batch_size: 32
  steps_per_epoch: 250
  val_items: 128
  num_workers: 1

trainer:
  max_steps: 1500
  precision: 32-true
  accelerator: cpu
