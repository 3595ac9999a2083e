# Ordinary bottle: breakaway 1.15 N·m, inside the 1.1-2.0 N·m "acceptable unscrewing
# torque" of beverage caps (PETplanet Insider 09/2016) and the 28 mm removal range.
# Kinetic torque ~0.26 x seal (mu_k/mu_s ~0.58 on the thread, and the seal breaks once).
name: b2
seal_torque: 1.15
kinetic_torque: 0.30
restiction_torque: 0.39
open_angle: 8.7
kinetic_slope: 0.0
thread_pitch: 0.0027
description: clean surfaces
