# Run folders under outputs/ (git-ignored); sweeps under outputs/multirun/. The
# microseconds (%f) keep two runs started in the same second apart.
run:
  dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  subdir: ${hydra.job.num}
job:
  chdir: false
