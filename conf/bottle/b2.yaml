# Ordinary bottle. See docs/calibration.md.
# seal_torque: SOURCED, 1.15 N·m, inside the 1.1-2.0 N·m "acceptable unscrewing torque" of
#   beverage caps (PETplanet Insider 09/2016) and the 0.54-1.42 N·m 28 mm removal range.
# kinetic_torque: CALIBRATED, ~0.26 x seal (motivated by mu_k/mu_s ~0.58 on the thread and
#   a seal that breaks once, but the factor is an estimate; the reference note suggests
#   0.35 x seal).
# restiction_torque: estimate, 1.3 x kinetic.
name: b2
seal_torque: 1.15
kinetic_torque: 0.30
restiction_torque: 0.39
open_angle: 8.7
kinetic_slope: 0.0
thread_pitch: 0.0027
description: clean surfaces
