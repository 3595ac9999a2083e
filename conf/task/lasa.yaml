# LASA handwriting (pip install "torchmosaic[lasa]"): s = 2-D position (mm), a = 2-D velocity
# (mm/s). Module discovery runs on the pool of all demonstrations of lasa.shapes, without
# labels; the LASA keys keep their schema's defaults (torchmosaic.tasks.lasa.config.LasaConfig).
name: lasa
