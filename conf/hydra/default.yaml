run:
  dir: outputs/${name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: multirun/${name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
