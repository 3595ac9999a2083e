# Robot evaluation (paper sec. 4.4, Algorithm 2). The values are the schema's defaults
# (torchmosaic.robot.config.RobotConfig; `python -m torchmosaic.train --help` lists them).
# This file holds only what differs from them (docs/configuration.md): the control rate,
# which is the one rate data.rate (the controller runs the models at their demonstrations'
# rate; the mixer's period is 1 / data.rate).
control_rate_hz: ${data.rate}
