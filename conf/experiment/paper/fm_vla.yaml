# @package _global_
# Table 1 row "fm_vla": the Stage-2 recipe with memory=fm_vae.   python train.py +experiment=paper/fm_vla task=buttons
defaults:
  - /experiment/stage2
  - override /memory: fm_vae

name: fm_vla_${task.name}
