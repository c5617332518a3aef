# @package _global_
# What the wipe and cups recipes (sim_wipe, sim_cups) share: the sim preset with obs=lowdim, word tokens and one
# continuous state token, goal chunks of 16 steps (each recipe picks relative or world-frame), compiled steps, a
# 1000-step weight EMA, a 60-min budget, and the evaluation with positions from the flow's noise mean, grippers
# sampled, re-planning every 3 steps (experiments/README.md, sessions 14-31).
defaults:
  - sim
  - override /obs: lowdim

backbone:
  tokenizer: words

model:
  compile_training: true
  policy:
    horizon: 16
    state_tokens: continuous

callbacks:
  weight_ema:
    decay: 0.999

trainer:
  max_steps: 100000  # the clock stops it first
  max_time: "00:01:00:00"

evaluation:
  execute_steps: 3
  workers: 1
  sample_temperature: 0.0
  gripper_temperature: 1.0
