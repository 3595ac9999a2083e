# No TensorBoard, no figures, no progress bars (tests, sweeps of many trials)
tensorboard: false
figures: false
progress: false
