# architecture ablation: a single-layer GRU (6 -> 256) over the same wrench history, trained end to end
defaults:
  - none
name: gru
row: fm_gru
long_history: force
encoder: gru
state_window: true
