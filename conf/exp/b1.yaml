# @package _global_
# Robot experiment on bottle b1 (trained, lubricated (easiest)), paper sec. 4.5: python -m torchmosaic.train +exp=b1
defaults:
  - override /bottle: b1

robot:
  cap: c3
