# Roll a Stage-2 checkpoint out with the paper's protocol (Appendix A.2) and score it:
#   python eval.py ckpt=outputs/fm_vla_buttons/<time>/checkpoints/best.ckpt
#   python eval.py ckpt=... trials="{1: 2, 3: 2}" videos=0 workers=2 max_episode_s=20
# The task (env, targets, default trials, seeds) is read from the checkpoint's training run.
ckpt: ???  # a Stage-2 checkpoint (train.py +experiment=paper/<row>)
trials: null  # {target: count}; null: the task's eval.trials (18 per task: 6 per N; cups 9 front + 9 back)
seed_start: null  # null: the task's eval.seed_start (1000000, disjoint from the demo seeds 0..N)
execute_steps: 10  # actions of each predicted chunk executed before re-planning
workers: 2  # spawned rollout processes, each loads the policy and builds its env once
videos: 3  # the first N trials get a head-camera MP4 and a right-wrist force PNG
max_episode_s: null  # null: the task's horizon_s; smaller values for quick checks
device: cpu  # where the workers run the policy (cuda: every worker holds its own copy)
compile: auto  # the workers run the denoising step through torch.compile: true | false | auto (from 4 trials per worker)
temporal_ensemble: null  # null, or m: each step executes the mean over every chunk predicted for it, weights exp(-m * age) with older ones heavier for m > 0 (ACT: 0.01)
hold_latch_mm: null  # goal-chunk policies: null, or mm; a chunk whose goals move less than this starts at the last commanded goal (holding still keeps one goal)
sample_temperature: 1.0  # scale of the flow's starting noise at each re-plan: 1 as trained, 0 the same chunk for the same history (less spread, see experiments/README.md)
gripper_temperature: null  # that scale on the gripper channels alone (null: sample_temperature): e.g. positions from the noise's mean, the open/close sampled
gripper_hold_s: null  # null, or seconds: once a gripper's executed command changes between open and closed it keeps it this long (fmvla.policy.gripper_hold)
unstick_s: null  # null, or seconds: once both hands have held still this long (longer than the demos' longest wait), re-plans sample at temperature 1 until they move (fmvla.policy.stall)
policy_server: null  # ws://host:port of `fmvla serve ckpt=<the same ckpt>`: actions over the network, one connection per worker
out_dir: null  # null: <the checkpoint's run folder>/eval (a loose checkpoint: this Hydra run's folder)
name: null  # wandb group; null: the training run's name (e.g. fm_vla_buttons)
wandb: true  # log metrics, trial table, videos and plots to wandb, offline (`wandb sync <out_dir>/wandb/offline-run-*`)
progress: true

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
