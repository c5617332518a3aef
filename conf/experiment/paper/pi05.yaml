# @package _global_
# Table 1 row "pi05": the Stage-2 recipe with memory=none.   python train.py +experiment=paper/pi05 task=buttons
defaults:
  - /experiment/stage2
  - override /memory: none

name: pi05_${task.name}
