# Lubricated bottle (paper sec. 4.1.1): the easiest. See docs/calibration.md.
# seal_torque: CALIBRATED to reproduce Table 2 (b1's phase I with the other bottles' phase
#   II). 0.30 N·m lies below the sourced 0.54-1.42 N·m removal range of 28 mm closures
#   (Vision Packaging chart; the reference note suggests 0.6); the lubricant is the reason
#   given, not a measured value. At 0.54 N·m Table 2 appears on 3 of 5 seeds.
# kinetic_torque: CALIBRATED, 0.4 x seal (an estimate: the lubricant lowers the running
#   friction less than the breakaway; Dulal et al. 2018 is qualitative).
# restiction_torque: estimate, ~1.3 x kinetic (no source measured re-stiction).
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b1
seal_torque: 0.30
kinetic_torque: 0.12
restiction_torque: 0.16
description: lubricated cap and bottle surfaces
