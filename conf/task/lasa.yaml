# LASA handwriting (pip install "torchmosaic[lasa]"): s = 2-D position (mm), a = 2-D velocity
# (mm/s). Module discovery runs on the pool of all demonstrations of lasa.shapes, without
# labels; the other LASA keys keep the schema's defaults (torchmosaic.config.TaskConfig).
name: lasa
