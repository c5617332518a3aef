kind: lowdim  # the visible-object state + both end-effector poses as one prefix token instead of images (CPU experiments)
cameras: []
image_dropout: 0.0
# append each object's position relative to each hand (what the wrist cameras show): a reach then only has
# to drive these to zero; see experiments/README.md ("Wipe and cups") for what it changed
hand_relative: false
# null | a distance in mm: with hand_relative, also append tanh(offset / this) of each offset. The offsets'
# normalising range covers carried objects (tens of cm), so the cm a grasp needs are a sliver of it; these
# are fine near the object and saturate far from it (experiments/README.md, session 42: a cups policy whose
# reach ignored the cup's y; session 43: with 30 mm it follows the cup, cups oracle 45/72 against 24/72; +preset=sim_cups sets it).
hand_relative_near_mm: null
# how orientations enter the observation: quat (the env's quaternions) | rot6d (two rotation-matrix columns).
# The hands' quaternions flip sign many times an episode (q and -q are one rotation; robosuite keeps w >= 0
# and a gripper pointing down has w near 0): rot6d has no such jumps,
# and on cups it made the policy lift; on wipe single runs differ by no more than two training seeds of quat do.
# See experiments/README.md ("Wipe and cups", "What rot6d loses on wipe")
rotation: quat
# rot6d's normalising range: unit (the entries' bound, [-1, 1]) | fitted (their 1-99% range, at least 0.05 wide)
rot6d_scale: unit
