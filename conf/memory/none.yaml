# pi0.5: the current observation only (Table 1 "pi0.5")
name: none
row: pi05  # the Table-1 row it reports as (fmvla.eval.table)
long_history: none
encoder: none
vae_checkpoint: null
state_window: false
state_window_s: 0.9  # FM-VLA's short joint-state window: 10 taps over 0.9 s
state_taps: 10
gru_hidden: 256
gru_frames_per_step: 1  # gru: k consecutive frames side by side per recurrent step, 1/k the sequential steps (1: one frame a step)
qformer_queries: 8
qformer_layers: 8
qformer_heads: 8
qformer_width: 256
qformer_frames_per_token: 1  # qformer: k consecutive frames side by side per key token, 1/k the tokens (1: one frame a token)
max_events: 4  # event_oracle only
force_window: false
force_window_s: 0.9  # TA-VLA: 10 wrench taps over 0.9 s
force_taps: 10
force_loss_weight: 0.1
visual_frames: 1
visual_stride_s: 1.5
# joint: the paper's suffix, the memory/state-window tokens attend with the noisy actions in every Euler step.
# cached (beyond the paper): they attend to the prefix and to each other only, conditioned on t = 0 at every
# step, so one pass per policy call puts them in the KV cache and the Euler steps only read them (lower latency)
attention: joint
# beyond the paper: std of Gaussian noise on the memory encoder's output (the VAE's posterior means) in
# training steps only; 0 is the paper's recipe
latent_noise: 0.0
