_target_: lightning.Trainer
accelerator: auto
devices: 1
max_steps: 100000
max_epochs: -1
max_time: null  # or "DD:HH:MM:SS": stop (checkpointed, published) after that much wall time, whatever max_steps says
precision: 32-true  # bf16-mixed on GPUs (the paper trained in bf16): trainer.precision=bf16-mixed
gradient_clip_val: 1.0
log_every_n_steps: 10
check_val_every_n_epoch: 1
num_sanity_val_steps: 0
enable_progress_bar: true
fast_dev_run: false  # true or N: N batches of train + valid, no checkpoints or loggers (a smoke test)
