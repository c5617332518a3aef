# The paper's state-only ablation: the same Perceiver-IO VAE over long joint-state histories (16-d)
defaults:
  - force_vae
kind: state_vae
net:
  in_dim: 16
