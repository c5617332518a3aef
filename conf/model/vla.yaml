# Stage 2: the pi0.5-style policy (fmvla.policy) with the memory variant of the `memory` group
_target_: fmvla.lit.vla_module.VLAModule
policy:
  obs: ${obs.kind}
  cameras: ${obs.cameras}
  image_dropout: ${obs.image_dropout}
  state_bins: 256
  state_tokens: embedding  # embedding: a token per discretised state dim; text: spelled in the prompt (pi0.5); continuous: one linear token (pi0)
  state_bin_embedding: table  # table: a free vector per bin; fourier: linear map of the bin's Fourier features
  lowdim_fourier_bands: 0  # obs=lowdim: 0, the object-state token is a linear map of the values; n: of the values + n octaves of their sines/cosines
  action_pad_dim: 32  # the loss covers only the env's real action dims (14); the rest are padding
  horizon: 30  # H
  max_text_tokens: 80  # the byte tokenizer spells the longest instruction (wipe) in ~75 tokens
  flow_steps: 10  # Euler steps at inference
  time_beta: [1.5, 1.0]
  time_min: 0.001
  memory: ${memory}
backbone: ${backbone}
lr: 5.0e-5  # paper (Table 5): AdamW, 1k warm-up, peak 5e-5, no decay
betas: [0.9, 0.95]
weight_decay: 1.0e-10  # openpi's AdamW default
warmup_steps: 1000
lr_decay_fraction: 0.0  # 0: the paper's warm-up then constant LR; f: a linear decay to 0 over the last f of max_steps
compile_training: false  # true: training steps run the joint transformer through torch.compile (validation and inference stay eager)
