#!/bin/bash
# The three-task VAE the sim columns' VAE rows read, from nothing to a checkpoint:
#   the three datasets (generated if missing) -> Stage 1 over all three, per-task normalised, soft clip 3,
#   9000 steps on one thread (capped at 90 min) -> outputs/vae3/<KIND>/checkpoints/last.ckpt
#
#   experiments/run_vae.sh force|state       then e.g. FORCE_VAE=outputs/vae3/force/checkpoints/last.ckpt \
#                                                      experiments/run_cell.sh cups fm_vla 0
#
# force: the Force-VAE (fm_vla, force_only); state: the State-VAE (state_only). The recipe is session 47's
# (experiments/README.md: "a soft clip makes the Force-VAE keep the count"). Resumable: rerun the same line
# (datasets continue from their parts, training from last.ckpt with its clock). Environment: PY (default
# .venv/bin/python), one torch thread.
set -euo pipefail
KIND=${1:?usage: experiments/run_vae.sh force|state}
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl} WANDB_MODE=${WANDB_MODE:-offline}
case "$KIND" in
  force) EXPERIMENT=vae_stage1_cpu ;;
  state) EXPERIMENT=state_vae_stage1_cpu ;;
  *) echo "run_vae.sh: unknown VAE '$KIND' (force, state)" >&2; exit 2 ;;
esac

source experiments/sim_data.sh
FILES=()
for task in buttons wipe cups; do
  ensure_data "$task"
  FILES+=("$DATA")
done
RUN=outputs/vae3/$KIND
if [ ! -f "$RUN/metrics.json" ]; then
  RESUME=()
  [ -f "$RUN/checkpoints/last.ckpt" ] && RESUME=("ckpt_path=$RUN/checkpoints/last.ckpt")
  "$PY" train.py "+experiment=$EXPERIMENT" data.normalize_per_task=true data.soft_clip=3.0 \
      "data.files=[$(IFS=,; echo "${FILES[*]}")]" torch_threads=1 trainer.max_steps=9000 \
      trainer.max_time=00:01:30:00 publish_to=null "hydra.run.dir=$RUN" "${RESUME[@]}"
fi
echo "$RUN/checkpoints/last.ckpt"
