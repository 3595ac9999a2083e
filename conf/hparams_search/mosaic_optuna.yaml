# @package _global_
# Optuna search over the mixer and the model sizes:
#   python -m torchmosaic.train +exp=b4 hparams_search=mosaic_optuna
# The app returns the metrics.json value named by `objective` (lower is better).
# Storage is in memory (optuna 2.10 + SQLAlchemy 2 cannot open sqlite). For a persistent,
# resumable study run an optuna >= 3 server or a journal file yourself and pass
# hydra.sweeper.storage=<url>, or rerun with the same hydra.sweeper.sampler.seed.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

objective: heldout_rmse.mosaic

hydra:
  mode: MULTIRUN
  sweeper:
    storage: null
    study_name: torchmosaic
    n_jobs: 1
    direction: minimize
    n_trials: 20
    sampler:
      seed: 1234
      n_startup_trials: 8
    params:
      mixer.smoothing: interval(0.0, 0.995)
      mixer.filter_domain: choice(log_likelihood, responsibility)
      mixer.responsibility: choice(joint, conditional)
      model.reg_covar: tag(log, interval(1e-8, 1e-3))
