# @package _global_
# Stage 2 recipe of the paper (Table 5), shared by every row in experiment/paper/: pi0.5 sizes, AdamW,
# 1k warm-up to 5e-5 then constant, global batch 32, 50k steps, bf16, the frozen VAE in eval mode.
# CPU: add +preset=sim (conf/preset/sim.yaml holds every CPU-scale change in one place).
defaults:
  - override /data: vla
  - override /model: vla
  - override /backbone: pi05
  - override /obs: rgb

row: ${memory.row}  # the Table-1 row id (fmvla.eval.table): each conf/memory/*.yaml names its row
name: ${memory.name}_${task.name}
stage: stage2
optimized_metric: valid/loss
monitor_mode: min
evaluation:
  enabled: true  # roll the best checkpoint out into <run>/eval/ after training (conf/train.yaml: evaluation)

model:
  lr: 5.0e-5
  warmup_steps: 1000

data:
  batch_size: 32

trainer:
  max_steps: 50000
  precision: bf16-mixed
  gradient_clip_val: 1.0
