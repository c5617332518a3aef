# The paper's Force-VAE (appendix: Force-VAE pretraining hyperparameters)
_target_: fmvla.lit.vae_module.HistoryVAEModule
kind: force_vae
net:
  in_dim: 6
  width: 384
  num_latents: 8  # K: the token ablation is K in {4, 8, 16, 32}
  latent_dim: 96  # d_z
  fourier_bands: 32
  fourier_max_freq: 1500.0
  # geometric bands from 1 to f_max/2. Perceiver's linear spacing repeats itself every ~250 frames here
  # (cos-similarity 0.989 between the codes of frames 180 and 428): the decoder, whose queries are
  # positions only, could then not tell 6 s from 14 s and never drew a contact peak (fmvla.modules.force_vae)
  fourier_spacing: log
  # fixed position scale: a frame's encoding never changes as the history grows. The finest Fourier band has a
  # period of 2 * max_frames / fourier_max_freq frames: 3000 -> 8 frames (0.27 s), sharp enough for a press
  # spike; 3000 frames = 100 s at 30 Hz (the longest episode + the 1000-frame pre-pad). At 20000 frames the
  # finest band would be 1.8 s and the decoder could not draw a contact. Longer horizons: raise both.
  max_frames: 3000
  enc_cross_blocks: 2
  enc_cross_head_dim: 64
  self_blocks: 10
  self_heads: 8
  self_head_dim: 32
  dec_cross_blocks: 2
  dec_heads: 8
  mlp_ratio: 4
  dropout: 0.1
  input_dropout: 0.2
beta: 1.0e-3
free_bits: 0.5  # nats per latent dimension
lr: 3.0e-4
betas: [0.9, 0.95]
weight_decay: 0.01  # not stated by the paper: torch's AdamW default
warmup_steps: 1000
lr_decay_fraction: 0.0  # 0: the paper's warm-up then constant LR; f: a linear decay to 0 over the last f of max_steps
decode_frames: null  # null: reconstruct every frame; N: a random subset of N frames per item (CPU presets)
# with decode_frames: the share of those frames drawn in proportion to the frame's deviation from its
# running median over 2 s (contacts), the rest uniformly; 0 is uniform (beyond the paper: fmvla.lit.vae_module)
decode_contact_share: 0.0
decode_unbiased: true  # importance weights keep the loss an estimate of the full MSE; false leans it to contacts
plot_every_n_epochs: 1
