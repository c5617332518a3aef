# @package _global_
# Table 1 row "force_only": the Stage-2 recipe with memory=force_only.   python train.py +experiment=paper/force_only task=buttons
defaults:
  - /experiment/stage2
  - override /memory: force_only

name: force_only_${task.name}
