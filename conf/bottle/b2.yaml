# Ordinary bottle. See docs/calibration.md.
# seal_torque: SOURCED, 1.15 N·m, inside the 1.1-2.0 N·m "acceptable unscrewing torque" of
#   beverage caps (PETplanet Insider 09/2016) and the 0.54-1.42 N·m 28 mm removal range.
# kinetic_torque: CALIBRATED, ~0.26 x seal (motivated by mu_k/mu_s ~0.58 on the thread and
#   a seal that breaks once, but the factor is an estimate; the reference note suggests
#   0.35 x seal).
# restiction_torque: estimate, 1.3 x kinetic.
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b2
seal_torque: 1.15
kinetic_torque: 0.30
restiction_torque: 0.39
description: clean surfaces
