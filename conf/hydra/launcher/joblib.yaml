# Several sweep jobs at once on one machine (joblib's loky worker processes):
#   python train.py -m hydra/launcher=joblib hydra.launcher.n_jobs=3 +experiment=paper/fm_vla task=cups,buttons,wipe +preset=sim
# Each job is a full training process: n_jobs x (torch threads + data workers) should fit the cores
# (e.g. OMP_NUM_THREADS=<cores / n_jobs>), and GPU jobs all see every GPU unless CUDA_VISIBLE_DEVICES splits them.
# Written out in full (not `defaults: [joblib]`): this file shadows the plugin's config of the same name.
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2  # jobs running at once; -1: one per CPU core
backend: null  # null: loky processes (`prefer`); a job inside a thread would share Lightning's global state
prefer: processes
require: null
verbose: 0
timeout: null  # per job, in seconds (loky)
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
