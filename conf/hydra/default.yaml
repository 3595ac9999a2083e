# Run folders under outputs/ (git-ignored); sweeps under outputs/multirun/. The
# microseconds (%f) keep two runs started in the same second apart.
run:
  dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  subdir: ${hydra.job.num}
job:
  chdir: false
# Each job's .hydra/{config,hydra,overrides}.yaml: written atomically by ConfigCopies (a
# kill leaves the whole file or none), in place of Hydra's own copies (output_subdir: null).
# FailedPoints: a sweep point stopped by bad input does not stop the sweep; at its end,
# failed.json at the sweep root lists the failed points, and the exit status is 2.
output_subdir: null
callbacks:
  config_copies:
    _target_: torchmosaic._hydra.ConfigCopies
    subdir: .hydra
  failed_points:
    _target_: torchmosaic._hydra.FailedPoints
