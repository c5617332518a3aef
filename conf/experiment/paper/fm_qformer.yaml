# @package _global_
# Table 1 row "fm_qformer": the Stage-2 recipe with memory=qformer.   python train.py +experiment=paper/fm_qformer task=buttons
defaults:
  - /experiment/stage2
  - override /memory: qformer

name: fm_qformer_${task.name}
