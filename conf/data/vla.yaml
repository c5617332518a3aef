# Stage 2: training windows of the task's dataset; the memory variant picks what an item carries
_target_: fmvla.lit.vla_datamodule.VLADataModule
memory: ${memory}
obs: ${obs.kind}
lowdim_hand_relative: ${oc.select:obs.hand_relative,false}  # obs=lowdim only (conf/obs/lowdim.yaml)
lowdim_near_mm: ${oc.select:obs.hand_relative_near_mm,null}  # obs.hand_relative only (conf/obs/lowdim.yaml)
lowdim_rotation: ${oc.select:obs.rotation,quat}  # obs=lowdim only (conf/obs/lowdim.yaml)
rot6d_scale: ${oc.select:obs.rot6d_scale,unit}  # obs.rotation=rot6d only (conf/obs/lowdim.yaml)
cameras: ${obs.cameras}
horizon: ${model.policy.horizon}
data_dir: ${paths.data_dir}
tasks: [ "${task.name}" ]
files: null
action_repr: delta  # delta (the env's per-step OSC deltas, the paper) | chunk_relative (position goals relative to the chunk's start) | chunk_absolute (world-frame position goals) | chunk_dual (both; relative when holding): fmvla/data/action_repr.py
dual_hold_mm: 5.0  # chunk_dual: a chunk's relative goals are executed when they move less than this (recorded in the checkpoint)
task: ${task.name}  # every data file must hold this task (refused at start otherwise: the evaluation builds its env)
task_env: ${task.env}  # ... and come from an env with these settings (all but those the evaluation sets: rendering, horizon_s, targets; render_geoms counts for obs=rgb); null: unchecked
batch_size: 32  # paper: global batch 32
val_batch_size: 32
steps_per_epoch: 1000
val_items: 256  # fixed, evenly spread validation windows
num_workers: 2
# N >= 1: a frozen VAE's latents computed once per demo and N pre-pad draws before training, not in every
# step (fmvla/lit/latent_cache.py); 0: encoded in the step, a fresh pre-pad per read (the paper)
memory_cache_draws: 0
# G > 1 (memory=gru only): a training batch holds batch_size / G demos, G windows of each under one shared
# pre-pad draw, so the GRU runs once per demo's history and reads each window's state at its own length
# (fmvla/data/vla_dataset.py, HistoryGroupBatchSampler); 1: every window drawn on its own (the paper)
items_per_history: 1
# p > 0: a training window whose action chunk ends before its demo's first event (click, wipe round) gets,
# with chance p, the instruction of a target drawn uniformly from its task's (the expert's actions before
# the first event are the same for every N, so the chunk stays right); 0: the demo's own (the paper)
instruction_swap: 0.0
# > 1: training windows from 1.5 s before to 3 s after a memory event (a click, a wipe round, a cup lift:
# events/<name> in the data) are drawn this many times as often as the others (1: uniform, the paper)
near_event_weight: 1.0
near_event_window_s: [1.5, 3.0]
prepad_max_frames: 1000  # training noise pre-pad of long histories (paper); a frozen VAE brings its own (its checkpoint)
prepad_sigma: 0.05
seed: ${seed}
