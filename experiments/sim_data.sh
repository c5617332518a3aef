# The sim columns' datasets, one per task (the sets the presets' recipes were measured on); sourced by
# experiments/run_cell.sh and experiments/run_vae.sh, in the repository root with PY set.
#   column_data TASK     sets DATA (the file) and GEN (its generate.py overrides); returns 2 for an unknown task
#   ensure_data TASK     generates DATA when it is missing (resumable: generate.py continues from its parts)

column_data() {
  case "$1" in
    buttons)
      DATA=data/buttons.hdf5
      GEN=(task=buttons num_demos=350) ;;
    wipe)
      DATA=data/wipe_dart_reach.hdf5
      GEN=(task=wipe num_demos=150 'task.expert.grasp_height=[0.0,0.012]'
           'task.expert.action_noise={std: 0.15, corr_s: 0.5, duty: 0.5, burst_s: 1.0, phases: [start, to_sponge, descend, lift, to_bowl]}') ;;
    cups)
      # the reach set with the left hand's reach to the block perturbed too (session 46: the oracle 30/36)
      DATA=data/cups_dart_reach_left.hdf5
      GEN=(task=cups num_demos=150 '~task.expert.action_noise'
           '+task.expert.action_noise=[{std: 0.3, corr_s: 0.5, duty: 0.6, burst_s: 1.0, phases: [start, to_hover, dwell_0, descend_front, dwell_1, to_back, pause_back, descend_back]}, {std: 0.3, corr_s: 0.5, duty: 0.6, burst_s: 1.0, arms: [left], phases: [left_to_block, left_descend]}]') ;;
    *) echo "${0##*/}: unknown task '$1' (buttons, wipe, cups)" >&2; return 2 ;;
  esac
}

ensure_data() {
  column_data "$1" || return $?
  [ -f "$DATA" ] || "$PY" generate.py workers=1 progress=false "out=$DATA" "${GEN[@]}"
}
