# MOSAIC mixer (paper sec. 3.3, 4.4, Algorithm 2)
smoothing: 0.95         # low-pass coefficient, in [0, 1); 0: no filter
filter_domain: log_likelihood   # what is filtered: log_likelihood | responsibility (the paper's sec. 4.4)
responsibility: joint   # joint (eq. 13) | conditional (original MOSAIC)
compensation_torque: 0.0
desired: progress       # s*_{t+1}: progress (barycenter velocity at the angle reached) | reference (at the time since the turn began) | constant
desired_velocity: 1.0   # rad/s, for desired=constant
dt: 0.01
