# Every run logs to wandb (offline by default: `wandb sync <run>/wandb/offline-run-*` later, or
# logger.wandb.offline=false after `wandb login`) and to a CSV file in the run folder.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: fmvla
  name: ${name}
  group: ${fmvla.wandb_group:${hydra:mode},${hydra:sweep.dir},${name}}  # a sweep's runs share one group
  job_type: ${stage}
  save_dir: ${paths.output_dir}
  offline: true
  tags: ${tags}
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  version: null  # csv/version_N/metrics.csv: a resumed run (ckpt_path=...) starts version_N+1, never erases N
