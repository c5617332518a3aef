# pi-MEM: 5 frames per camera at a 1.5 s stride through causal temporal attention in the vision tower
defaults:
  - none
name: pi_mem
row: pi_mem
visual_frames: 5
