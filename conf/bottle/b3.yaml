# Tighter bottle: 1.35 N·m, below the 2 N·m that 97.6 % of people aged 50-94 can open
# (Voorbij & Steenbekkers 2002); dry surfaces run a little harder than b2's.
name: b3
seal_torque: 1.35
kinetic_torque: 0.36
restiction_torque: 0.47
open_angle: 8.7
kinetic_slope: 0.0
thread_pitch: 0.0027
description: dry, slightly rough surfaces
