# The one training entry:  python train.py +experiment=<name>   (experiments: conf/experiment/)
#   Stage 1:  python train.py +experiment=vae_stage1        (paper recipe; vae_stage1_cpu: 2-core CPU preset)
#   Stage 2:  python train.py +experiment=paper/fm_vla task=buttons   (+preset=sim: the CPU sizes and budget)
# `experiment` is not in these defaults on purpose: an experiment file overrides groups and values.
defaults:
  - task: buttons
  - paths: default
  - data: history
  - model: force_vae
  - backbone: sim  # Stage 2 only: sim (CPU) | pi05 (real sizes)
  - obs: rgb  # Stage 2 only: rgb | lowdim
  - memory: none  # Stage 2 only: none | fm_vae | force_only | state_only | gru | qformer | ta_vla | pi_mem
  - trainer: default
  - logger: default
  - callbacks: default
  - hydra: default
  - _self_

row: null  # Stage 2 (conf/experiment/stage2.yaml): the memory's Table-1 row id
name: train  # run name: output folder, wandb run name and group (experiments set it)
stage: stage1  # wandb job_type
seed: 0
tags: []
ckpt_path: null  # resume a run from this Lightning checkpoint
optimized_metric: valid/recon  # what train.py returns (sweepers minimise/maximise it)
monitor_mode: min
torch_threads: null  # CPU threads for torch (null: torch's default); the sim preset uses 1
flush_denormal: true  # CPU: subnormal floats -> 0 (a trained Q-Former step ran 4.4x faster; experiments/README.md)
publish_to: null  # also copy the best checkpoint here (Stage 1 publishes the encoder Stage 2 reads)
publish_force: false  # publish even over a checkpoint trained more steps (the replaced one is kept either way)
evaluation:  # after training, roll the best checkpoint out with the paper's protocol (Stage 2)
  enabled: false
  trials: null  # null: the task's eval.trials (18: 6 per N; cups 9 + 9)
  execute_steps: 10
  workers: 2
  videos: 3
  max_episode_s: null
  compile: auto  # torch.compile the workers' denoising step: true | false | auto (from 4 trials per worker)
  temporal_ensemble: null  # null, or m: each step executes the mean over the chunks predicted for it (eval.yaml)
  sample_temperature: 1.0  # scale of the flow's starting noise (eval.yaml)
  gripper_temperature: null  # that scale on the gripper channels alone (eval.yaml)
  hold_latch_mm: null  # goal-chunk policies: a near-still chunk starts at the last commanded goal (eval.yaml)
  gripper_hold_s: null  # a gripper keeps an executed open/close change this long (eval.yaml)
  unstick_s: null  # once both hands have held still this long, re-plans sample at temperature 1 (eval.yaml)
