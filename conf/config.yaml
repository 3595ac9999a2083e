# torchmosaic training app: python -m torchmosaic.train +exp=b4
# Schema: torchmosaic/config.py (registered as "config_schema" by torchmosaic/train.py).
defaults:
  - config_schema
  - data: default
  - cluster: default
  - model: default
  - mixer: default
  - robot: default
  - bottle: b4
  - logger: default
  - task: bottle
  - hydra: default
  - _self_
  - hparams_search: null   # e.g. hparams_search=mosaic_optuna

seed: 0
checkpoint: null        # evaluate/play: the checkpoint to load (train refuses one)
episodes: 20            # robot episodes per controller
render: false
objective: heldout_rmse.mosaic   # the metrics.json value returned to sweepers
