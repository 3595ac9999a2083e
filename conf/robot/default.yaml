# Robot evaluation (paper sec. 4.4, Algorithm 2). The values are the schema's defaults
# (torchmosaic.robot.config.RobotConfig; `python -m torchmosaic.train --help` lists them).
# This file holds only what differs from them (docs/configuration.md): nothing.
