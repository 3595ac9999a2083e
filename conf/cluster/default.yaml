# Module discovery (paper sec. 3.2.2, 4.3.1): pairwise soft-DTW divergence, Algorithm 1.
# The values are the schema's defaults (torchmosaic.config.ClusterConfig; `python -m
# torchmosaic.train --help` lists each key, its choices and its default). This file holds
# only what differs from them (docs/configuration.md): nothing.
