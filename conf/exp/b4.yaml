# @package _global_
# Robot experiment on bottle b4 (trained, adhesive (hardest)), paper sec. 4.5: python -m torchmosaic.train +exp=b4
defaults:
  - override /bottle: b4

robot:
  cap: c3
