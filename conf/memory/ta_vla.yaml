# TA-VLA: one token of 10 recent wrench taps before the noisy actions + future-force prediction (38-d flow target)
defaults:
  - none
name: ta_vla
row: ta_vla
force_window: true
