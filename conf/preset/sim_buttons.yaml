# @package _global_
# The sim preset with the buttons column's oracle recipe (experiments/README.md, "Manipulation with the true
# count", session 12: obs=lowdim, the env's per-step deltas, a 60-min budget on one thread; 30/36 with the true count).
#   python train.py +experiment=diagnostic/event_oracle task=buttons +preset=sim_buttons
# Only with task=buttons (refused otherwise).
defaults:
  - sim
  - override /obs: lowdim

preset_task: buttons  # run_training refuses another task

trainer:
  max_steps: 100000  # the clock stops it first
  max_time: "00:01:00:00"

evaluation:
  trials: {1: 12, 2: 12, 3: 12}
  workers: 1
