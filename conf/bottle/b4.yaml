# Adhesive on the surfaces (paper sec. 4.1.1): the hardest. See docs/calibration.md.
# seal_torque: CALIBRATED within a constraint. 3 N·m is just below the 3.2-5.6 N·m
#   application range of 70 mm closures (TricorBraun) and below the note's suggested 4 N·m,
#   so that a hand can grip it on c3 (4 N·m on a 19 mm cap needs more than 420 N).
# kinetic_torque: CALIBRATED to reproduce Table 2: a third of the seal puts b4's later
#   cycles with the other bottles' first ones. The reference note suggests 0.25 x seal,
#   with which Table 2 appears on 2 of 5 seeds.
# kinetic_slope: estimate (no source), the adhesive wearing off along the thread.
# restiction_torque: estimate, 1.3 x kinetic.
# Fields not given here keep the schema's defaults (torchmosaic.data.bottle.Bottle: open_angle
# 8.7 rad, thread_pitch 2.7 mm, kinetic_slope 0, the seal drag and the spreads).
defaults:
  - bottle_schema
  - _self_
name: b4
seal_torque: 3.00
kinetic_torque: 1.00
restiction_torque: 1.30
kinetic_slope: -0.03
description: adhesive material on the cap and bottle surfaces
