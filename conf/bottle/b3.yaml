# Tighter bottle: 1.6 N·m, below the 2 N·m that 97.6 % of people aged 50-94 can open
# (Voorbij & Steenbekkers 2002).
name: b3
seal_torque: 1.60
kinetic_torque: 0.45
restiction_torque: 0.58
open_angle: 8.7
kinetic_slope: 0.0
thread_pitch: 0.0027
description: dry, slightly rough surfaces
