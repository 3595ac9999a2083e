# @package _global_
# Robot experiment on bottle b6 (unseen, tighter than b3, below b4), paper sec. 4.5: python -m torchmosaic.train +exp=b6
# (the robot's cap is c3, the schema's default robot.cap, as on the paper's robot)
defaults:
  - override /bottle: b6
