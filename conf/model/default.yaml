# Forward/inverse GMMs per module (paper sec. 3.2.3, 4.3.2). The values are the schema's
# defaults (torchmosaic.config.ModelConfig; `python -m torchmosaic.train --help` lists
# them). This file holds only what differs from them (docs/configuration.md): nothing.
