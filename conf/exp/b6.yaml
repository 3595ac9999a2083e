# @package _global_
# Robot experiment on bottle b6 (unseen, tighter than b3, below b4), paper sec. 4.5: python -m torchmosaic.train +exp=b6
defaults:
  - override /bottle: b6

robot:
  cap: c3
