kind: lowdim  # the visible-object state as one prefix token instead of images (fast CPU experiments)
cameras: []
image_dropout: 0.0
