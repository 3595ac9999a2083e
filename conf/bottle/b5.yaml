# Unseen bottle for the robot tests: friction between b2 and b3.
name: b5
seal_torque: 1.25
kinetic_torque: 0.33
restiction_torque: 0.43
open_angle: 8.7
kinetic_slope: 0.0
thread_pitch: 0.0027
description: unseen, between b2 and b3
