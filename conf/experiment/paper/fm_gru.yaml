# @package _global_
# Table 1 row "fm_gru": the Stage-2 recipe with memory=gru.   python train.py +experiment=paper/fm_gru task=buttons
defaults:
  - /experiment/stage2
  - override /memory: gru

name: fm_gru_${task.name}
