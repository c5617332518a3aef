# pi-MEM: 5 frames per camera at a 1.5 s stride through causal temporal attention in the vision tower.
# With obs=lowdim (the CPU presets) the 5 low-dim observations at that stride (now and 4 past) are 5 prefix tokens
# with the same fixed temporal embedding (zero at now); an rgb policy does not learn the sim tasks' manipulation on CPU
# (experiments/README.md: buttons rgb pi0.5 and pi-MEM 0/36 each, session 7)
defaults:
  - none
name: pi_mem
row: pi_mem
visual_frames: 5
