# Tighter bottle. See docs/calibration.md.
# seal_torque: CALIBRATED, retuned toward b2's so that b3's phases cluster with b2's (Table
#   2). The source gives only a bound: 2 N·m is openable by 97.6 % of people aged 50-94
#   (Voorbij & Steenbekkers 2002); the reference note suggests 2.0 N·m.
# kinetic_torque: CALIBRATED, ~0.27 x seal ("dry surfaces run a little harder than b2's").
# restiction_torque: estimate, 1.3 x kinetic.
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b3
seal_torque: 1.35
kinetic_torque: 0.36
restiction_torque: 0.47
description: dry, slightly rough surfaces
