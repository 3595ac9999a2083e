# MOSAIC mixer (paper sec. 3.3, 4.4, Algorithm 2). The values are the schema's defaults
# (torchmosaic.config.MixerConfig; `python -m torchmosaic.train --help` lists them). This
# file holds only what differs from them (docs/configuration.md): nothing.
