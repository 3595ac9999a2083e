# Robot evaluation (paper sec. 4.4, Algorithm 2); schema: torchmosaic.robot.config.RobotConfig
evaluate: true
model_path: null          # a full MJCF (e.g. local mujoco_menagerie kuka_iiwa_14/iiwa14.xml)
cap: c3
physics_dt: 0.002         # 500 Hz physics
control_rate_hz: 100.0    # controller, mixer and Jacobian rate
cycles: 4
max_cycles: 15
cycle_angle: null         # null: the demonstrated mean from the checkpoint
angle_noise: 0.0005       # rad, filtered 100 Hz wrist-joint reading (x 0.5-1.5 per episode)
torque_noise: 0.0005      # N·m
friction_randomization: null  # null: each episode's bottle re-tightened as the demonstrator's (bottle.seal_spread, thread_spread); r: all friction x U(1-r, 1+r)
grasp_offset_std: 0.001   # m
max_grip: 300.0           # N, total squeeze
max_cap_torque: 5.0       # N·m
min_grip: 5.0
joint_stiffness: 400.0
joint_damping: 40.0
jacobian_tolerance: 0.002  # rad; reuse the pk Jacobian while joints 1-6 stay this close (0 = every control step)
wrist_margin: 0.15
turn_timeout: 4.0
episode_timeout: 90.0
ramp_rate: 3.0
ramp_grip_ratio: 72.37    # N per N·m: 1.1 x the slip limit of c3 (mu 0.8, r 19 mm); benchmarks/tune_ramp.py
ramp_max_torque: 3.3      # tuned on b1 + b4 (benchmarks/tune_ramp.py): the lowest plateau opening both in >= 95 % of 10 episodes, seed 1000, the demonstrator's spread
previous_action: measured  # a_{t-1}: measured (F/T + fingertips, Alg. 2 line 4) | commanded (a departure)
compensation: true        # Alg. 2 line 16: the wrist adds joint 7's own inertia and damping
rendered_inertia: 0.001   # kg·m², the light hand the wrist renders while the cap turns (a person's hand)
velocity_noise: 0.001     # rad/s, joint 7 velocity in the physics-rate loop
grip_noise: 0.2           # N, fingertip grip fed back as a_{t-1}
grip_integral_gain: 20.0  # 1/s, fingertip-force loop
free_torque: 0.03         # N·m: below it while the wrist turns, the thread has run out
controllers: [mosaic, single, hard_switch, ramp, human]
workers: 0                # 0: one process per core
render: false
render_fps: 15
trace_episodes: 1
progress: true
