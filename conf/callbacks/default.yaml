model_checkpoint:
  _target_: fmvla.lit.checkpointing.BestAndLatestCheckpoint  # last.ckpt: the latest step, not the best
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
weight_ema: null  # an EMA of the weights (validated, checkpointed and evaluated in place of the raw ones): preset/sim
