kind: rgb  # head + both wrist cameras through the vision tower (datasets need images: `fmvla rerender`)
cameras: [head, right_wrist, left_wrist]
image_dropout: 0.4  # per view, training only (the paper's p)
