# @package _global_
# Table 1 row "state_only": the Stage-2 recipe with memory=state_only.   python train.py +experiment=paper/state_only task=buttons
defaults:
  - /experiment/stage2
  - override /memory: state_only

name: state_only_${task.name}
