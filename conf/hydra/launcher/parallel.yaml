# Local parallel runs with joblib (hydra/launcher=parallel, or the plugin's own joblib)
defaults:
  - joblib

n_jobs: 2
backend: loky
