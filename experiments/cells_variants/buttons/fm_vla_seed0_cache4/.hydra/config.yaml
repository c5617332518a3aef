task:
  name: buttons
  num_demos: 350
  env:
    control_freq: 20
    horizon_s: 45.0
    wrench_freq: 100
    wrench_noise:
      force_white_std: 0.15
      torque_white_std: 0.004
      force_bias_std: 0.6
      torque_bias_std: 0.015
      bias_tau_s: 30.0
    cameras:
    - head
    - right_wrist
    - left_wrist
    camera_height: 64
    camera_width: 64
    render_geoms: collision
    still_duration_s: 3.0
    still_radius: 0.004
    gravity_compensation: true
    force_limit: 70.0
    force_limit_window_s: 0.15
    end_on_failure: true
    init_joint_noise: 0.02
    targets:
    - 1
    - 2
    - 3
    button_x_range:
    - -0.05
    - 0.08
    button_y_range:
    - -0.32
    - -0.18
    click_depth: 0.009
    rearm_depth: 0.004
  expert:
    start_delay_s:
    - 0.2
    - 4.0
    hover_height:
    - 0.008
    - 0.011
    hover_dwell_s:
    - 0.3
    - 3.0
    descent_speed:
    - 0.05
    - 0.12
    extra_depth:
    - 0.002
    - 0.005
    hold_s:
    - 0.05
    - 0.3
    push_ramp:
    - 0.002
    - 0.004
    transit_speed: 0.25
    tap_share: 0.0
    tap_depth:
    - 0.0015
    - 0.003
    tap_descent_speed:
    - 0.04
    - 0.06
    action_noise:
      std: 0.0
      corr_s: 0.5
      duty: 1.0
      burst_s: 1.0
      phases: null
  eval:
    trials:
      1: 6
      2: 6
      3: 6
    seed_start: 1000000
paths:
  data_dir: data
  output_dir: ${hydra:runtime.output_dir}
  checkpoint_dir: checkpoints
  force_vae_ckpt: ${paths.checkpoint_dir}/force_vae.ckpt
  state_vae_ckpt: ${paths.checkpoint_dir}/state_vae.ckpt
data:
  _target_: fmvla.lit.vla_datamodule.VLADataModule
  memory: ${memory}
  obs: ${obs.kind}
  lowdim_hand_relative: ${oc.select:obs.hand_relative,false}
  lowdim_near_mm: ${oc.select:obs.hand_relative_near_mm,null}
  lowdim_rotation: ${oc.select:obs.rotation,quat}
  rot6d_scale: ${oc.select:obs.rot6d_scale,unit}
  cameras: ${obs.cameras}
  horizon: ${model.policy.horizon}
  data_dir: ${paths.data_dir}
  tasks:
  - ${task.name}
  files:
  - data/buttons.hdf5
  action_repr: delta
  dual_hold_mm: 5.0
  task: ${task.name}
  task_env: ${task.env}
  batch_size: 16
  val_batch_size: 32
  steps_per_epoch: 250
  val_items: 128
  num_workers: 1
  memory_cache_draws: 4
  items_per_history: 1
  instruction_swap: 0.0
  near_event_weight: 1.0
  near_event_window_s:
  - 1.5
  - 3.0
  prepad_max_frames: 1000
  prepad_sigma: 0.05
  seed: ${seed}
model:
  _target_: fmvla.lit.vla_module.VLAModule
  policy:
    obs: ${obs.kind}
    cameras: ${obs.cameras}
    image_dropout: ${obs.image_dropout}
    state_bins: 256
    state_tokens: embedding
    state_bin_embedding: fourier
    lowdim_fourier_bands: 0
    action_pad_dim: 32
    horizon: 30
    max_text_tokens: 80
    flow_steps: 10
    time_beta:
    - 1.5
    - 1.0
    time_min: 0.001
    memory: ${memory}
  backbone: ${backbone}
  lr: 0.001
  betas:
  - 0.9
  - 0.95
  weight_decay: 1.0e-10
  warmup_steps: 100
  lr_decay_fraction: 0.0
  compile_training: false
backbone:
  vision:
    image_size: 64
    patch_size: 16
    width: 128
    depth: 4
    heads: 4
    mlp_dim: 256
    layer_norm_eps: 1.0e-06
    temporal_every: 4
  lm:
    width: 128
    depth: 4
    heads: 4
    kv_heads: 1
    head_dim: 32
    mlp_dim: 256
    rms_eps: 1.0e-06
    rope_theta: 10000.0
    vocab_size: ${fmvla.tokenizer_vocab:${..tokenizer}}
  expert:
    width: 96
    depth: 4
    heads: 4
    kv_heads: 1
    head_dim: 32
    mlp_dim: 256
    rms_eps: 1.0e-06
    rope_theta: 10000.0
    vocab_size: 0
  pretrained: null
  pretrained_expected: false
  tokenizer: null
  freeze_vision: false
  train_expert_only: false
  gradient_checkpointing: false
obs:
  kind: lowdim
  cameras: []
  image_dropout: 0.0
  hand_relative: false
  hand_relative_near_mm: null
  rotation: quat
  rot6d_scale: unit
memory:
  name: fm_vae
  row: fm_vla
  long_history: force
  encoder: vae
  vae_checkpoint: /work/wt-s47v/outputs/s47/vae3_clip3/checkpoints/last.ckpt
  state_window: true
  state_window_s: 0.9
  state_taps: 10
  gru_hidden: 256
  gru_frames_per_step: 1
  qformer_queries: 8
  qformer_layers: 8
  qformer_heads: 8
  qformer_width: 256
  qformer_frames_per_token: 1
  max_events: 4
  force_window: false
  force_window_s: 0.9
  force_taps: 10
  force_loss_weight: 0.1
  visual_frames: 1
  visual_stride_s: 1.5
  attention: joint
  latent_noise: 0.0
trainer:
  _target_: lightning.Trainer
  accelerator: cpu
  devices: 1
  max_steps: 100000
  max_epochs: -1
  max_time: 00:01:00:00
  precision: 32-true
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  enable_progress_bar: true
  fast_dev_run: false
logger:
  wandb:
    _target_: lightning.pytorch.loggers.WandbLogger
    project: fmvla
    name: ${name}
    group: ${fmvla.wandb_group:${hydra:mode},${hydra:sweep.dir},${name}}
    job_type: ${stage}
    save_dir: ${paths.output_dir}
    offline: true
    tags: ${tags}
  csv:
    _target_: lightning.pytorch.loggers.CSVLogger
    save_dir: ${paths.output_dir}
    name: csv
    version: null
callbacks:
  model_checkpoint:
    _target_: fmvla.lit.checkpointing.BestAndLatestCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: best
    monitor: ${optimized_metric}
    mode: ${monitor_mode}
    save_last: true
    save_top_k: 1
    auto_insert_metric_name: false
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: step
  weight_ema:
    _target_: fmvla.lit.weight_ema.ForeachEMAWeightAveraging
    decay: 0.995
    update_starting_at_step: ${model.warmup_steps}
row: ${memory.row}
name: fm_vla_${task.name}
stage: stage2
seed: 0
tags: []
ckpt_path: null
optimized_metric: valid/loss
monitor_mode: min
torch_threads: 1
flush_denormal: true
publish_to: null
publish_force: false
evaluation:
  enabled: true
  trials:
    1: 12
    2: 12
    3: 12
  execute_steps: 10
  workers: 1
  videos: 0
  max_episode_s: null
  compile: auto
  temporal_ensemble: null
  sample_temperature: 1.0
  gripper_temperature: null
  hold_latch_mm: null
  gripper_hold_s: null
  unstick_s: null
preset_task: buttons
