# Lubricated bottle (paper sec. 4.1.1): the easiest. Low end of the 0.54-1.42 N·m removal
# range for 28 mm closures (Vision Packaging chart), reduced further by the lubricant.
# Kinetic torque 0.4 x seal: the lubricant lowers the running friction less than the
# breakaway (erucamide slip agents set both; Dulal et al. 2018, J. Appl. Polym. Sci.).
name: b1
seal_torque: 0.30
kinetic_torque: 0.12
restiction_torque: 0.16
open_angle: 8.7          # ~500 deg of thread: 4-6 strokes of 90-120 deg (paper sec. 4.1)
kinetic_slope: 0.0
thread_pitch: 0.0027     # PCO 1881, 2.7 mm
description: lubricated cap and bottle surfaces
