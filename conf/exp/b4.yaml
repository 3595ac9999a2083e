# @package _global_
# Robot experiment on bottle b4 (trained, adhesive (hardest)), paper sec. 4.5: python -m torchmosaic.train +exp=b4
# (the robot's cap is c3, the schema's default robot.cap, as on the paper's robot)
defaults:
  - override /bottle: b4
