kind: lowdim  # the visible-object state + both end-effector poses as one prefix token instead of images (CPU experiments)
cameras: []
image_dropout: 0.0
