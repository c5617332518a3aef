# python generate.py task=buttons num_demos=350 workers=2   (writes data/buttons.hdf5)
defaults:
  - task: buttons
  - _self_

num_demos: ${task.num_demos}  # the paper's count per task (buttons 350, wipe 200, cups 200)
workers: 2
out: data/${task.name}.hdf5
seed_start: 0  # demo seeds are seed_start, seed_start+1, ...; evaluation uses task.eval.seed_start (disjoint)
render: false  # cameras during generation (slow); `fmvla rerender` adds images from stored states later
overwrite: false
valid_fraction: 0.1
progress: true
plot_first: false  # also plot demo 0's wrench (channel plot_channel) next to the dataset
plot_channel: fz  # fx fy fz tx ty tz fnorm tnorm: a press pushes along the sensor's z

hydra:
  run:
    dir: outputs/generate/${task.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
