data_dir: data  # generated datasets: data/<task>.hdf5 (python generate.py task=<task>)
output_dir: ${hydra:runtime.output_dir}  # this run's folder: checkpoints/, plots/, csv/, wandb/, metrics.json
checkpoint_dir: checkpoints  # published Stage-1 encoders that Stage-2 runs read
force_vae_ckpt: ${paths.checkpoint_dir}/force_vae.ckpt  # written by +experiment=vae_stage1* (publish_to)
state_vae_ckpt: ${paths.checkpoint_dir}/state_vae.ckpt  # written by +experiment=state_vae_stage1*
