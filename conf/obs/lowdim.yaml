kind: lowdim  # the visible-object state + both end-effector poses as one prefix token instead of images (CPU experiments)
cameras: []
image_dropout: 0.0
# append each object's position relative to each hand (what the wrist cameras show): a reach then only has
# to drive these to zero; see experiments/README.md ("Wipe and cups") for what it changed
hand_relative: false
# how orientations enter the observation: quat (the env's quaternions) | rot6d (two rotation-matrix columns).
# The hands' quaternions flip sign many times an episode (q and -q are one rotation; robosuite keeps w >= 0
# and a gripper pointing down has w near 0): rot6d has no such jumps,
# and on cups it made the policy lift; on wipe single runs differ by no more than two training seeds of quat do.
# See experiments/README.md ("Wipe and cups", "What rot6d loses on wipe")
rotation: quat
# rot6d's normalising range: unit (the entries' bound, [-1, 1]) | fitted (their 1-99% range, at least 0.05 wide)
rot6d_scale: unit
