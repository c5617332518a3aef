# Stage 1: long histories from episode start to a random cut, pooled over task files (inverse-frequency sampling)
_target_: fmvla.lit.history_datamodule.HistoryDataModule
data_dir: ${paths.data_dir}
tasks: [buttons, wipe, cups]  # files <data_dir>/<task>.hdf5; or give `files: [a.hdf5, ...]`
files: null
stream: wrench  # wrench | joint_state (the State-VAE)
arm: right  # which wrist's F/T stream (the paper: right)
rate: 30.0  # Hz after the anti-aliased causal resample
ema_alpha: 0.3
batch_size: 512  # paper: 64 x 8 GPUs
val_batch_size: 64
steps_per_epoch: 1000  # one "epoch" = this many sampled batches, then validation
num_workers: 2
whole_prob: 0.2  # fraction of items that are whole episodes (the rest cut at a uniform random frame)
prepad_max: 1000  # frames of N(0, sigma) noise pre-pad, uniform length (paper: 1000); training only
prepad_sigma: 0.05
normalize_per_task: false  # true: each task its own q01/q99 as well (the paper pools one); the checkpoint keeps both
soft_clip: null  # c > 0: frames bounded as c * tanh(y / c), so rare impact spikes stop ruling the MSE; null: off (the paper)
length_grouping: 0  # N >= 2: batches of similar-length items, sorted within pools of N batches (less padding); 0: off
seed: ${seed}
