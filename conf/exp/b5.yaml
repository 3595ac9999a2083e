# @package _global_
# Robot experiment on bottle b5 (unseen, friction between b2 and b3), paper sec. 4.5: python -m torchmosaic.train +exp=b5
defaults:
  - override /bottle: b5

robot:
  cap: c3
