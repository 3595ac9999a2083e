# Adhesive on the surfaces (paper sec. 4.1.1): the hardest. 3 N·m breakaway, inside the
# 3.2-5.6 N·m application range of 70 mm closures (TricorBraun) and kept within what a
# hand grips on c3. The adhesive keeps the running torque high (a third of the seal),
# which is what puts b4's later cycles with the other bottles' first ones (Table 2).
name: b4
seal_torque: 3.00
kinetic_torque: 1.00
restiction_torque: 1.30
open_angle: 8.7
kinetic_slope: -0.03
thread_pitch: 0.0027
description: adhesive material on the cap and bottle surfaces
