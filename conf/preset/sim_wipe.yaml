# @package _global_
# The sim preset plus the wipe column's best CPU recipe so far (experiments/README.md, sessions 26-31: the env's
# quaternions, world-frame goal chunks of 16 steps, a 1000-step weight EMA, a 60-min budget on one thread; evaluated
# with positions from the flow's noise mean, grippers sampled; 21/72 with the true count). The half-deep policy
# that suits cups is not kept here (session 42: 3/72).
#   python train.py +experiment=diagnostic/event_oracle task=wipe +preset=sim_wipe 'data.files=[data/wipe_dart_reach.hdf5]'
# Its data: the reach-noise DART demos (the `python generate.py task=wipe ... out=data/wipe_dart_reach.hdf5` line in
# experiments/README.md, "Wipe and cups on DART demos"). Only with task=wipe (refused otherwise).
defaults:
  - sim_goal_chunks

preset_task: wipe  # run_training refuses another task

data:
  action_repr: chunk_absolute

evaluation:
  trials: {1: 12, 2: 12, 3: 12}
