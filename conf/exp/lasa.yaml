# @package _global_
# LASA handwriting (issue 12, docs/lasa.md): python -m torchmosaic.train +exp=lasa
# Needs pip install "torchmosaic[lasa]". s = 2-D position (mm), a = 2-D velocity (mm/s), 25 Hz
# (lasa.rate; the mixer's period is 1 / lasa.rate). The mixer's default smoothing 0.8 is a 0.18 s
# time constant at 25 Hz (0.045 s for the bottle's 100 Hz); LASA set 0.8 before it was the default.
defaults:
  - override /task: lasa

cluster:
  threshold: auto          # no same-setup groups: the best-silhouette cut (cluster.py)
model:
  selection: bic
  forward_candidates: [1, 2, 3, 4, 6, 8, 10, 12]
  inverse_candidates: [1, 2, 3, 4, 6, 8, 10, 12]
  single_candidates: [1, 2, 4, 6, 8, 12, 16, 20, 25, 30]
robot:
  evaluate: false          # no robot stage for LASA
objective: sea_mean.mosaic
