# @package _global_
# Diagnostic: FM-VLA's layout with the true event count in place of the Force-VAE tokens (memory=event_oracle).
#   python train.py +experiment=diagnostic/event_oracle task=buttons +preset=sim obs=lowdim
# Outside experiment/paper/, so `glob(paper/*)` sweeps of Table 1 never include it.
defaults:
  - /experiment/stage2
  - override /memory: event_oracle

name: event_oracle_${task.name}
