# TensorBoard, figures and progress bars on: the schema's defaults
# (torchmosaic.config.LoggerConfig). This file holds only what differs from them: nothing.
