# modality ablation: the State-VAE over the long joint-state history replaces the Force-VAE
defaults:
  - fm_vae
name: state_only
row: state_only
long_history: joint_state
vae_checkpoint: ${paths.state_vae_ckpt}
