# @package _global_
# The sim preset plus the cups column's best CPU recipe so far (experiments/README.md, sessions 25-43: rot6d,
# hand-relative offsets and their near-field values, goal chunks of 16 steps relative to the chunk's start, a
# half-deep policy, a 1000-step weight EMA, a 60-min budget on one thread; evaluated with positions from the flow's
# noise mean, grippers sampled, re-plans sampled once both hands have held still 3.5 s). With it (before unstick_s)
# the cups oracle succeeds 45/72 on the task's square knob (55/72 with task.env.knob_length=0.06; experiments/
# README.md, session 43).
#   python train.py +experiment=diagnostic/event_oracle task=cups +preset=sim_cups 'data.files=[data/cups_dart_reach.hdf5]'
# Its data: the reach-noise DART demos (the `python generate.py task=cups ... out=data/cups_dart_reach.hdf5` line in
# experiments/README.md, "Cups on reach-focused DART demos"). Only with task=cups (refused otherwise).
defaults:
  - sim_goal_chunks

preset_task: cups  # run_training refuses another task

obs:
  rotation: rot6d
  hand_relative: true
  hand_relative_near_mm: 30  # square knob 45/72 against 24/72 without; 6 cm knob 55/72 against 32/72 (session 43)

backbone:
  lm: {depth: 2}
  expert: {depth: 2}

data:
  action_repr: chunk_relative

evaluation:
  trials: {0: 18, 1: 18}
  # out of a still hover (longer than the demos' longest wait, 2.0 s): pi0.5 1/36 -> 15/36 (p = 3e-5), the oracle
  # 23/36 -> 27/36 (experiments/README.md, session 44); the cups column of Table 1 is read with it
  unstick_s: 3.5
