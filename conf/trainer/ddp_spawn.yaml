# Local multi-process DDP whose ranks are started with multiprocessing spawn (gloo on CPU, nccl on GPU):
#   python train.py -m trainer=ddp_spawn trainer.devices=2 trainer.accelerator=cpu ...
# The right choice inside a local Hydra multirun (basic or joblib launcher): plain `ddp` starts ranks 1..N-1 by
# re-running the script's command line (sys.argv) in new processes, and under `-m` that command line is the
# whole sweep, so every child launches the sweep again (the ranks never meet, jobs collide in the sweep dir).
# Spawn starts fresh interpreters that run only trainer.fit: results come back to the job's process. Model and
# data must be picklable; spawn start-up costs seconds per run; one process per device, as ddp.
defaults:
  - default
strategy: ddp_spawn
devices: 2
num_nodes: 1
sync_batchnorm: false
