# torchmosaic training app: python -m torchmosaic.train +exp=b4
# Schema: torchmosaic/config.py, registered as "config_schema" by torchmosaic/_hydra.py. Its
# defaults are the values (seed 0, episodes 20, ...): the files of the groups below hold only
# what differs from them (docs/configuration.md); --help lists every key.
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
