# Unseen bottle for the robot tests: tighter than b3, below b4.
name: b6
seal_torque: 2.30
kinetic_torque: 0.70
restiction_torque: 0.91
open_angle: 8.7
kinetic_slope: -0.02
thread_pitch: 0.0027
description: unseen, between b3 and b4
