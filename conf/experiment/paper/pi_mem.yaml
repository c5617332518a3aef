# @package _global_
# Table 1 row "pi_mem": the Stage-2 recipe with memory=pi_mem.   python train.py +experiment=paper/pi_mem task=buttons
defaults:
  - /experiment/stage2
  - override /memory: pi_mem

name: pi_mem_${task.name}
