# Demonstrations (paper sec. 4.1-4.2): synthesized by default; data=recorded or data=rosbag
# read a folder. The values are the schema's defaults (torchmosaic.tasks.bottle.config.DataConfig;
# `python -m torchmosaic.train --help` lists them). This file holds only what differs from
# them (docs/configuration.md): nothing.
