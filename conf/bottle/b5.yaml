# Unseen bottle for the robot tests: friction between b2 and b3.
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b5
seal_torque: 1.25
kinetic_torque: 0.33
restiction_torque: 0.43
description: unseen, between b2 and b3
