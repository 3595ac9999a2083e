# Unseen bottle for the robot tests: tighter than b3, below b4.
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b6
seal_torque: 2.30
kinetic_torque: 0.70
restiction_torque: 0.91
kinetic_slope: -0.02
description: unseen, between b3 and b4
