# @package _global_
# Robot experiment on bottle b5 (unseen, friction between b2 and b3), paper sec. 4.5: python -m torchmosaic.train +exp=b5
# (the robot's cap is c3, the schema's default robot.cap, as on the paper's robot)
defaults:
  - override /bottle: b5
