# MOSAIC mixer (paper sec. 3.3, 4.4, Algorithm 2)
smoothing: 0.8          # low-pass coefficient on the responsibilities, in [0, 1)
responsibility: joint   # joint (eq. 13) | conditional (original MOSAIC)
compensation_torque: 0.0
desired: reference      # s*_{t+1}: reference (barycenter velocity) | constant
desired_velocity: 1.0   # rad/s, for desired=constant
dt: 0.01
