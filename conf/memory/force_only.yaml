# modality ablation: the Force-VAE tokens without the state-window token
defaults:
  - fm_vae
name: force_only
row: force_only
state_window: false
