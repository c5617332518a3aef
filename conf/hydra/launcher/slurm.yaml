# Sweep jobs as a SLURM job array (submitit); each job gets `nodes` x `tasks_per_node` processes, one per GPU:
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=gpu trainer=ddp trainer.devices=4 \
#       +experiment=paper/fm_vla,paper/pi05 task=cups,buttons,wipe
# Lightning reads the ranks from SLURM's environment, so tasks_per_node must equal trainer.devices and nodes
# trainer.num_nodes (both follow the trainer config here; the base config's values: don't sweep them).
# The submitting command waits for the array and then writes the tables (conf/hydra/default.yaml callbacks);
# logs and pickles: <sweep dir>/.submitit/<job id>/. Re-running the command resumes (DONE jobs are skipped).
# Every other sbatch option: hydra.launcher.additional_parameters={mail-user:me@lab.org,mail-type:END}.
defaults:
  - submitit_slurm

partition: null  # sbatch --partition (cluster-specific: set it)
account: null
qos: null
constraint: null  # e.g. h100
nodes: ${oc.select:trainer.num_nodes,1}
gpus_per_node: ${oc.select:trainer.devices,1}
tasks_per_node: ${oc.select:trainer.devices,1}  # one process per GPU (trainer=ddp / trainer=fsdp)
cpus_per_task: 8  # data workers + the main thread of each rank
mem_gb: 64  # per node
timeout_min: 2880  # 48 h: the paper's 50k Stage-2 steps (a requeued job restarts from scratch, see max_num_timeout)
max_num_timeout: 0  # requeues after a timeout; raise only with ckpt_path resume in place
array_parallelism: 64  # jobs of the array running at once
setup:  # shell lines run in the sbatch script before srun
  - export WANDB_MODE=offline
  - export MUJOCO_GL=egl
