# architecture ablation: a Q-Former (8 queries, 8 cross-attention layers, 8 heads, width 256), trained end to end
defaults:
  - none
name: qformer
row: fm_qformer
long_history: force
encoder: qformer
state_window: true
