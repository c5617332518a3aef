# FM-VLA: K frozen Force-VAE tokens (posterior means -> zero-init linear) + one state-window token
defaults:
  - none
name: fm_vae
row: fm_vla
long_history: force
encoder: vae
vae_checkpoint: ${paths.force_vae_ckpt}
state_window: true
