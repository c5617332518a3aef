# @package _global_
# Table 1 row "ta_vla": the Stage-2 recipe with memory=ta_vla.   python train.py +experiment=paper/ta_vla task=buttons
defaults:
  - /experiment/stage2
  - override /memory: ta_vla

name: ta_vla_${task.name}
