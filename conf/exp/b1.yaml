# @package _global_
# Robot experiment on bottle b1 (trained, lubricated (easiest)), paper sec. 4.5: python -m torchmosaic.train +exp=b1
# (the robot's cap is c3, the schema's default robot.cap, as on the paper's robot)
defaults:
  - override /bottle: b1
