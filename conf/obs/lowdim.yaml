kind: lowdim  # the visible-object state + both end-effector poses as one prefix token instead of images (CPU experiments)
cameras: []
image_dropout: 0.0
# append each object's position relative to each hand (what the wrist cameras show): a reach then only has
# to drive these to zero; see experiments/README.md ("Wipe and cups") for what it changed
hand_relative: false
