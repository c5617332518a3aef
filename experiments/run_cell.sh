#!/bin/bash
# One Table-1 cell of the sim column recipes, from nothing to a committed result:
#   the task's dataset (generated if missing) -> Stage 2 at the task's preset (60 min on one thread, then the
#   preset's 36-trial evaluation) -> the cell archived into experiments/cells/<task>/<row>_seed<seed>.
#
#   experiments/run_cell.sh TASK ROW [SEED]        e.g. experiments/run_cell.sh cups pi05 0
#   VARIANT=NAME experiments/run_cell.sh TASK ROW SEED OVERRIDE...   a lever measured against the recipe, e.g.
#       VARIANT=cache4 FORCE_VAE=... experiments/run_cell.sh buttons fm_vla 0 data.memory_cache_draws=4
#   (extra Hydra overrides need a VARIANT name: such a cell is kept apart, in experiments/cells_variants/<task>/
#   <row>_seed<seed>_<NAME>, so it never enters the recipe's Table 1; `data.files=[...]` among them trains on those
#   files, which must exist, instead of the column's set)
#
# ROW: a Table-1 row (pi05 ta_vla pi_mem force_only state_only fm_gru fm_qformer fm_vla) or event_oracle (the
# true-progress diagnostic). force_only / fm_vla need FORCE_VAE=<Force-VAE checkpoint>, state_only STATE_VAE=<...>
# (the three-task VAEs: experiments/run_vae.sh force|state). Resumable: rerun the same line after a stop
# (the dataset continues from its parts, training from last.ckpt with its clock). Environment: PY (default
# .venv/bin/python), STEPS (a step budget instead of the clock, below), one torch thread; run at most two side by
# side on 2 cores.
set -euo pipefail
TASK=${1:?usage: experiments/run_cell.sh TASK ROW [SEED]}
ROW=${2:?usage: experiments/run_cell.sh TASK ROW [SEED]}
SEED=${3:-0}
EXTRA=("${@:4}")
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl} WANDB_MODE=${WANDB_MODE:-offline}

source experiments/sim_data.sh
column_data "$TASK" || exit 2

case "$ROW" in
  event_oracle) EXPERIMENT=diagnostic/event_oracle ;;
  pi05|ta_vla|pi_mem|force_only|state_only|fm_gru|fm_qformer|fm_vla) EXPERIMENT=paper/$ROW ;;
  *) echo "run_cell.sh: unknown row '$ROW'" >&2; exit 2 ;;
esac
MEMORY_ARGS=()
case "$ROW" in
  force_only|fm_vla) MEMORY_ARGS=("memory.vae_checkpoint=${FORCE_VAE:?$ROW needs FORCE_VAE=<Force-VAE checkpoint> (experiments/run_vae.sh force makes one)}") ;;
  state_only) MEMORY_ARGS=("memory.vae_checkpoint=${STATE_VAE:?state_only needs STATE_VAE=<State-VAE checkpoint> (experiments/run_vae.sh state makes one)}") ;;
  # 3 frames side by side per GRU step: the row's step ~3x faster at the sim preset (experiments/README.md,
  # session 48); GRU_ITEMS_PER_HISTORY=G also shares one GRU pass between G windows of a demo (default 1: not)
  fm_gru) MEMORY_ARGS=("memory.gru_frames_per_step=${GRU_FRAMES_PER_STEP:-3}"
                       "data.items_per_history=${GRU_ITEMS_PER_HISTORY:-1}") ;;
  # 3 frames side by side per key token: the row's step ~1.7x faster at the sim preset (the same section)
  fm_qformer) MEMORY_ARGS=("memory.qformer_frames_per_token=${QFORMER_FRAMES_PER_TOKEN:-3}") ;;
esac

# STEPS=<n>: a step budget instead of the preset's clock (e.g. an architecture row at the steps FM-VLA reached in
# its 60 min); such a cell is kept apart from the clock-budgeted ones: experiments/cells_steps/<task>/<row>_seed<s>_steps<n>
CELLS=cells
NAME=${ROW}_seed$SEED
BUDGET_ARGS=()
if [ -n "${STEPS:-}" ]; then
  [[ "$STEPS" =~ ^[1-9][0-9]*$ ]] || { echo "run_cell.sh: STEPS='$STEPS' is not a positive step count" >&2; exit 2; }
  CELLS=cells_steps
  NAME=${NAME}_steps$STEPS
  BUDGET_ARGS=("trainer.max_steps=$STEPS" "trainer.max_time=00:12:00:00")  # the clock only as a cap (and a record)
fi
if [ ${#EXTRA[@]} -gt 0 ] || [ -n "${VARIANT:-}" ]; then
  [ ${#EXTRA[@]} -gt 0 ] || { echo "run_cell.sh: VARIANT='${VARIANT}' without overrides: name the overrides that make it a variant" >&2; exit 2; }
  [[ "${VARIANT:-}" =~ ^[A-Za-z0-9][A-Za-z0-9_-]*$ ]] || {
    echo "run_cell.sh: overrides '${EXTRA[*]}' need VARIANT=<name> (letters, digits, _ or -): a variant's cell is kept apart from the recipe's" >&2; exit 2; }
  for o in "${EXTRA[@]}"; do
    case "$o" in
      hydra.*|seed=*|task=*|+experiment=*|+preset=*|ckpt_path=*)
        echo "run_cell.sh: override '$o' is set by the script itself (task, row, seed, run folder)" >&2; exit 2 ;;
      data.files=*)  # a variant's own demos (e.g. other expert settings): they must exist, nothing is generated for them
        DATA_OVERRIDE=$o ;;
    esac
  done
  CELLS=cells_variants
  NAME=${NAME}_$VARIANT
fi
CELL=experiments/$CELLS/$TASK/$NAME
RUN=outputs/$CELLS/$TASK/$NAME
if [ -e "$CELL" ]; then echo "$CELL exists: this cell is done"; exit 0; fi

if [ -n "${DATA_OVERRIDE:-}" ]; then
  for f in $(echo "${DATA_OVERRIDE#data.files=}" | tr -d '[]' | tr ',' ' '); do
    [ -f "$f" ] || { echo "run_cell.sh: $DATA_OVERRIDE: no file $f (a variant's data is not generated here)" >&2; exit 2; }
  done
  DATA_ARG=()
else
  ensure_data "$TASK"
  DATA_ARG=("data.files=[$DATA]")
fi
RESUME=()
[ -f "$RUN/checkpoints/last.ckpt" ] && RESUME=("ckpt_path=$RUN/checkpoints/last.ckpt")
if [ ! -f "$RUN/eval/metrics.json" ]; then
  "$PY" train.py "+experiment=$EXPERIMENT" "task=$TASK" "+preset=sim_$TASK" "seed=$SEED" "${DATA_ARG[@]}" \
      torch_threads=1 evaluation.videos=0 "${MEMORY_ARGS[@]}" "${BUDGET_ARGS[@]}" "${EXTRA[@]}" "hydra.run.dir=$RUN" "${RESUME[@]}"
fi
"$PY" -m fmvla.eval.archive "$RUN" --into "experiments/$CELLS/$TASK"
