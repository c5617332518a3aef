csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  version: null  # csv/version_N/metrics.csv: a resumed run (ckpt_path=...) starts version_N+1, never erases N
