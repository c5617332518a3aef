# The default callbacks + a rollout evaluation during training; the checkpoint then keeps the best SUCCESS RATE
# (not the lowest loss). Use:  python train.py +experiment=paper/fm_vla task=buttons +preset=sim callbacks=eval
#   callbacks.evaluation.every_n_steps=500 callbacks.evaluation.trials="{1: 2, 2: 2, 3: 2}"
defaults:
  - default
  - _self_

model_checkpoint:
  monitor: eval/success_rate
  mode: max
  # save where an evaluation just ran (eval/success_rate exists only from the first evaluation on)
  every_n_train_steps: ${callbacks.evaluation.every_n_steps}
evaluation:
  _target_: fmvla.eval.callback.EvaluationCallback
  every_n_steps: 1000
  trials: null  # {target: count}; null: the task's full protocol (18 trials)
  execute_steps: 10
  workers: 2
  videos: 2  # per evaluation: the first N trials get a video + wrench plot in <run>/eval_step<N>/ (and in wandb)
  max_episode_s: null  # null: the task's horizon_s
  device: cpu
  compile: auto  # torch.compile the workers' denoising step: true | false | auto (from 4 trials per worker)
  temporal_ensemble: null  # null, or m: each step executes the mean over the chunks predicted for it (eval.yaml)
  sample_temperature: 1.0  # scale of the flow's starting noise (eval.yaml)
  gripper_temperature: null  # that scale on the gripper channels alone (eval.yaml)
  seed_start: null  # null: the selection seeds (fmvla.eval.runner.SELECTION_SEED_START), disjoint from the test seeds
